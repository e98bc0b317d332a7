"""mmengine metrics: ``RoadsideKittiMetric`` and ``Rope3DMetric``."""
from __future__ import annotations

import os.path as osp
from typing import Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
from mmengine.evaluator import BaseMetric
from mmengine.logging import print_log
from mmdet3d.registry import METRICS

from .evaluate import apply_protocol
from .evaluate import difficulty_levels as levels_of_mode
from .evaluate import (evaluate_kitti, evaluate_rope3d, format_kitti_table,
                       format_rope3d_table)
from .info_io import (FrameInfo, check_dair_states, load_info_frames,
                      predictions_to_annos)
from .kitti_ap import EVAL_TYPES, OVERALL_DIFFICULTY, DifficultyLevel
from .kitti_format import write_kitti_label
from .protocol import ROPE3D_FINE_TO_COARSE, RoiMask, describe_protocol

__all__ = ['RoadsideKittiMetric', 'Rope3DMetric']

DEFAULT_IOU = dict(Car=0.5, Pedestrian=0.25, Cyclist=0.25)


def _frame_file_id(sample_idx) -> str:
    if isinstance(sample_idx, (int, np.integer)):
        return f'{int(sample_idx):06d}'
    return str(sample_idx)


def _np(x):
    if hasattr(x, 'detach'):
        return x.detach().cpu().numpy()
    return x


def _levels(difficulty_levels: Sequence) -> tuple:
    """``DifficultyLevel`` objects or their keyword dicts -> a tuple of
    ``DifficultyLevel``."""
    return tuple(lv if isinstance(lv, DifficultyLevel) else DifficultyLevel(
        **lv) for lv in difficulty_levels)


class _RoadsideMetricBase(BaseMetric):
    """Shared: collecting predictions, the info file, protocol, submission.

    The keyword arguments ``max_distance``, ``roi_mask``, ``roi_min_row``,
    ``bbox_source``, ``device``, ``format_only``, ``submission_prefix``,
    ``prefix`` and ``collect_device`` of both metrics are this class's (one
    set of defaults, see :class:`RoadsideKittiMetric`).
    """

    default_prefix = 'Roadside'

    def __init__(self,
                 ann_file: str,
                 metric: str = 'R40',
                 classes: Optional[Sequence[str]] = None,
                 class_merge: Optional[Mapping[str, Sequence[str]]] = None,
                 max_distance: Optional[float] = None,
                 roi_mask: Optional[str] = None,
                 roi_min_row: int = 200,
                 bbox_source: str = 'auto',
                 device: str = 'auto',
                 format_only: bool = False,
                 submission_prefix: Optional[str] = None,
                 prefix: Optional[str] = None,
                 collect_device: str = 'cpu') -> None:
        super().__init__(collect_device=collect_device, prefix=prefix)
        if format_only and submission_prefix is None:
            raise ValueError('format_only=True needs submission_prefix (the '
                             'folder for the KITTI text files)')
        if bbox_source not in ('auto', 'pred', 'projected'):
            raise ValueError(f'bbox_source {bbox_source!r} not in auto/pred/'
                             'projected')
        if max_distance is not None and not max_distance > 0:
            raise ValueError(f'max_distance must be > 0, got {max_distance}')
        if metric not in ('R40', 'R11'):
            raise ValueError(f"metric must be 'R40' or 'R11', got {metric!r}")
        self.ann_file = ann_file
        self.metric = metric
        self.classes = list(classes) if classes is not None else None
        self.class_merge = dict(class_merge) if class_merge else None
        self.max_distance = max_distance
        self.roi_mask = roi_mask
        self.roi_min_row = roi_min_row
        self.bbox_source = bbox_source
        self.device = device
        self.format_only = format_only
        self.submission_prefix = submission_prefix

    # ------------------------------------------------------------------
    def process(self, data_batch: dict, data_samples: Sequence[dict]) -> None:
        """Keep the predictions of each sample as numpy arrays."""
        for ds in data_samples:
            p3 = ds['pred_instances_3d']
            boxes = p3['bboxes_3d']
            boxes = boxes.tensor if hasattr(boxes, 'tensor') else boxes
            res = dict(sample_idx=ds['sample_idx'],
                       img_path=ds.get('img_path'),
                       bboxes_3d=np.asarray(_np(boxes), dtype=np.float64),
                       scores_3d=np.asarray(_np(p3['scores_3d']),
                                            dtype=np.float64),
                       labels_3d=np.asarray(_np(p3['labels_3d']),
                                            dtype=np.int64))
            p2 = ds.get('pred_instances')
            if p2 is not None and 'bboxes' in p2:
                res['bboxes'] = np.asarray(_np(p2['bboxes']), dtype=np.float64)
            self.results.append(res)

    def _dataset_classes(self, meta_classes: List[str]) -> List[str]:
        if self.dataset_meta and self.dataset_meta.get('classes'):
            return [str(c) for c in self.dataset_meta['classes']]
        return meta_classes

    def _collect(self, results: List[dict]):
        """GT and detection annos of the evaluated frames."""
        meta_classes, frames = load_info_frames(self.ann_file)
        ds_classes = self._dataset_classes(meta_classes)
        gts, dts, infos, names = [], [], [], []
        seen = set()
        for r in results:
            idx = r['sample_idx']
            if idx not in frames:
                raise KeyError(f'prediction for sample_idx {idx!r} has no '
                               f'frame in {self.ann_file}')
            if idx in seen:
                raise ValueError(f'two predictions for sample_idx {idx!r}')
            seen.add(idx)
            info: FrameInfo = frames[idx]
            where = f'{self.ann_file}: frame {idx!r}'
            pred_2d = {'bboxes': r['bboxes']} if 'bboxes' in r else None
            dt = predictions_to_annos(
                dict(bboxes_3d=r['bboxes_3d'],
                     scores_3d=r['scores_3d'],
                     labels_3d=r['labels_3d']), pred_2d, ds_classes,
                info.cam2img, info.img_shape, self.bbox_source, where)
            gts.append(info.annos)
            dts.append(dt)
            infos.append(info)
            names.append(where)
        if len(frames) > len(results):
            print_log(
                f'{len(frames) - len(results)} frames of '
                f'{self.ann_file} have no prediction and are not '
                'evaluated',
                logger='current')
        self._ds_classes = ds_classes
        return gts, dts, infos, names

    def _write_submission(self, dts: List[dict], infos: List[FrameInfo]):
        for dt, info in zip(dts, infos):
            path = osp.join(self.submission_prefix,
                            f'{_frame_file_id(info.sample_idx)}.txt')
            write_kitti_label(path, dt, with_score=True)
        print_log(
            f'wrote {len(dts)} KITTI result files to '
            f'{self.submission_prefix}',
            logger='current')

    def _roi(self) -> Optional[RoiMask]:
        return RoiMask(self.roi_mask, self.roi_min_row) \
            if self.roi_mask else None

    def _check_gt(self, gts: List[dict], names: List[str]) -> None:
        """Checks of the GT annos before the protocol (none here)."""

    def _evaluated_annos(self, results: List[dict], drop_unmapped_gt: bool):
        """``(gts, dts, infos)`` after the protocol (class merging, ROI mask,
        maximum distance), or ``None`` with ``format_only``; the submission
        files are written first when ``submission_prefix`` is set."""
        gts, dts, infos, names = self._collect(results)
        if self.submission_prefix is not None:
            self._write_submission(dts, infos)
        if self.format_only:
            return None
        self._check_gt(gts, names)
        fxs = [
            i.cam2img[0, 0] if i.cam2img is not None else None for i in infos
        ]
        gts, dts, _ = apply_protocol(gts, dts, self.class_merge,
                                     drop_unmapped_gt, self._roi(), fxs,
                                     self.max_distance, names)
        return gts, dts, infos


@METRICS.register_module()
class RoadsideKittiMetric(_RoadsideMetricBase):
    """KITTI-protocol AP3D / APBEV / AP2D for roadside data sets, on CPU.

    Args:
        ann_file: info file with the ground truth.
        metric: ``'R40'`` (40 recall positions) or ``'R11'``.
        iou_thresholds: ``{class: IoU}`` or a list of them (several
            settings); an IoU is one value for 2D/BEV/3D or a
            ``(2d, bev, 3d)`` triple.  Default: DAIR-V2X-I paper setting
            ``Car 0.5, Pedestrian 0.25, Cyclist 0.25``.
        classes: evaluated classes (default: the dataset's metainfo classes,
            or the keys of ``class_merge``).
        difficulty_mode: ``'kitti'`` (float truncation), ``'dair'``
            (DAIR-V2X-I integer states, compared with the KITTI limits as
            the DAIR-V2X benchmark does: truncation state 1/2 is ignored at
            every level, occlusion state 0/1/2 = easy/moderate/hard), or
            ``'overall'`` (one level without limits).
        difficulty_levels: explicit levels (overrides ``difficulty_mode``).
        class_merge: ``{target: [source names]}`` applied to GT and
            predictions (e.g. ``dict(Car=['Car', 'Van', 'Truck', 'Bus'])``).
        similar_classes: GT names ignored per class (default KITTI's Van for
            Car, Person_sitting for Pedestrian).
        compute_aos: also report AOS (keyword only).
        max_distance: drop GT and predictions farther than this (m, ground
            distance ``hypot(x, z)``).
        roi_mask: mask image or per-camera mask folder (:class:`RoiMask`).
        roi_min_row: first image row of the ROI (Rope3D devkit: 200).
        bbox_source: 2D boxes of predictions: ``'auto'``, ``'pred'`` or
            ``'projected'`` (see :func:`predictions_to_annos`).
        device: overlap device (``'auto'``: numba.cuda when a GPU exists).
        format_only: only write KITTI text files.
        submission_prefix: folder for ``{sample_idx}.txt`` result files.
        prefix: metric-name prefix (default ``'Roadside'``).
        collect_device: ``'cpu'`` or ``'gpu'``.
        (``max_distance`` ... ``collect_device``: keyword arguments, passed on
        to the shared base class.)

    Result keys: ``'<cls>/AP3D_R40_<easy|moderate|hard>@<iou>'`` and the
    same with ``APBEV`` and ``AP2D`` (their own thresholds), AP in percent.
    """

    def __init__(self,
                 ann_file: str,
                 metric: str = 'R40',
                 iou_thresholds: Union[Mapping, Sequence[Mapping]] = None,
                 classes: Optional[Sequence[str]] = None,
                 difficulty_mode: str = 'kitti',
                 difficulty_levels: Optional[Sequence] = None,
                 class_merge: Optional[Mapping[str, Sequence[str]]] = None,
                 similar_classes: Optional[Mapping[str, Sequence[str]]] = None,
                 *,
                 compute_aos: bool = False,
                 **kwargs) -> None:
        super().__init__(ann_file,
                         metric=metric,
                         classes=classes,
                         class_merge=class_merge,
                         **kwargs)
        self.iou_thresholds = iou_thresholds if iou_thresholds is not None \
            else dict(DEFAULT_IOU)
        self.difficulty_mode = difficulty_mode
        if difficulty_levels is not None:
            self.levels = _levels(difficulty_levels)
        else:
            self.levels = levels_of_mode(difficulty_mode)
        self.similar_classes = similar_classes
        self.compute_aos = compute_aos

    def protocol_description(self, classes, n_frames) -> str:
        return describe_protocol(metric=f'AP|{self.metric}',
                                 difficulty=self.difficulty_mode,
                                 levels=[lv.name for lv in self.levels],
                                 classes=classes,
                                 class_merge=self.class_merge,
                                 max_distance=self.max_distance,
                                 roi_mask=self.roi_mask,
                                 frames=n_frames)

    def _check_gt(self, gts: List[dict], names: List[str]) -> None:
        if self.difficulty_mode == 'dair':
            for g, where in zip(gts, names):
                check_dair_states(g, where)

    def compute_metrics(self, results: List[dict]) -> Dict[str, float]:
        annos = self._evaluated_annos(results, drop_unmapped_gt=False)
        if annos is None:
            return {}
        gts, dts, _ = annos
        classes = self.classes or (list(self.class_merge)
                                   if self.class_merge else self._ds_classes)
        metrics, raw = evaluate_kitti(gts,
                                      dts,
                                      classes,
                                      self.iou_thresholds,
                                      metric=self.metric,
                                      difficulties=self.levels,
                                      eval_types=EVAL_TYPES,
                                      similar_classes=self.similar_classes,
                                      compute_aos=self.compute_aos,
                                      device=self.device)
        table = format_kitti_table(
            raw, 'RoadsideKittiMetric | ' +
            self.protocol_description(classes, len(gts)))
        print_log('\n' + table, logger='current')
        return metrics


@METRICS.register_module()
class Rope3DMetric(_RoadsideMetricBase):
    """Rope3D benchmark: AP3D per coarse class, the devkit similarity terms
    (ACS, AOS, AAS, AGD), S and Rope_score; see :mod:`.rope3d`.

    Args:
        ann_file: info file (frames need ``denorm`` for AGD).
        classes: coarse classes (default Car, Big_Vehicle, Cyclist,
            Pedestrian).
        iou_thresholds: 3D IoU threshold(s) of the AP (one or a list, e.g.
            ``[0.5, 0.7]``), applied to every class.
        metric: ``'R40'`` or ``'R11'``.
        class_merge: fine -> coarse mapping (default the devkit's
            :data:`ROPE3D_FINE_TO_COARSE`); GT of unmapped types is dropped
            as in the devkit.
        difficulty_levels: AP levels (default one level without limits).
        match_iou: 2D IoU of the similarity matching (devkit 0.5).
        min_height_3d: similarity height filter (devkit 1.0 m).
        weights: ``(w1, w2)`` of Rope_score (Rope3D paper: 8, 2).
        pedestrian_ry_from_gt: the devkit's step giving matched pedestrian
            detections the GT heading (default True).
        roi_mask, roi_min_row, max_distance, bbox_source, device,
        format_only, submission_prefix, prefix, collect_device: as in
            :class:`RoadsideKittiMetric`.

    Result keys: ``'<cls>/AP3D_R40@0.50'`` (and APBEV/AP2D),
    ``'<cls>/ACS'``, ``/AOS``, ``/AAS``, ``/AGD``, ``/S`` (percent),
    ``'<cls>/rope_score@0.50'``, ``'<cls>/num_pairs'``.
    """

    def __init__(self,
                 ann_file: str,
                 classes: Sequence[str] = ('Car', 'Big_Vehicle', 'Cyclist',
                                           'Pedestrian'),
                 iou_thresholds: Union[float, Sequence[float]] = 0.5,
                 metric: str = 'R40',
                 class_merge: Optional[Mapping[
                     str, Sequence[str]]] = ROPE3D_FINE_TO_COARSE,
                 difficulty_levels: Optional[Sequence] = None,
                 match_iou: float = 0.5,
                 min_height_3d: float = 1.0,
                 weights: Sequence[float] = (8, 2),
                 pedestrian_ry_from_gt: bool = True,
                 **kwargs) -> None:
        super().__init__(ann_file,
                         metric=metric,
                         classes=classes,
                         class_merge=class_merge,
                         **kwargs)
        self.iou_thresholds = iou_thresholds
        self.levels = _levels(difficulty_levels) if difficulty_levels else \
            OVERALL_DIFFICULTY
        self.match_iou = match_iou
        self.min_height_3d = min_height_3d
        self.weights = tuple(weights)
        self.pedestrian_ry_from_gt = pedestrian_ry_from_gt

    def compute_metrics(self, results: List[dict]) -> Dict[str, float]:
        annos = self._evaluated_annos(results, drop_unmapped_gt=True)
        if annos is None:
            return {}
        gts, dts, infos = annos
        metrics, raw = evaluate_rope3d(
            gts,
            dts, [i.denorm for i in infos],
            self.classes,
            self.iou_thresholds,
            metric=self.metric,
            difficulties=self.levels,
            match_iou=self.match_iou,
            min_height_3d=self.min_height_3d,
            weights=self.weights,
            pedestrian_ry_gt=self.pedestrian_ry_from_gt,
            device=self.device)
        header = 'Rope3DMetric | ' + describe_protocol(
            metric=f'AP3D|{self.metric}',
            classes=self.classes,
            class_merge=self.class_merge,
            match_iou=self.match_iou,
            min_height_3d=self.min_height_3d,
            pedestrian_ry_from_gt=self.pedestrian_ry_from_gt,
            max_distance=self.max_distance,
            roi_mask=self.roi_mask,
            frames=len(gts))
        print_log('\n' + format_kitti_table(raw, header) +
                  format_rope3d_table(raw),
                  logger='current')
        return metrics

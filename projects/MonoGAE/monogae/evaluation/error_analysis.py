"""Error analysis of monocular 3D detections (issue 13): what limits the AP.

Pure functions over per-frame annos (layout in :mod:`.kitti_ap`), testable without a
model; ``tools/analyze_errors.py`` runs a checkpoint and calls :func:`analyze`.

1. **Matching** (:func:`match_frame`): per class, predictions in descending score
   order each take the unmatched ground truth of their class with the highest 2D IoU
   (:func:`.overlaps.image_box_overlap`) when it is ``>= match_iou`` (0.5).
2. **Statistics** (:func:`error_table`, :func:`error_statistics`), per class and
   distance bin of the ground truth (``hypot(x, z)`` of the bottom centre, the
   conventions' "distance"; default bins 0-30, 30-60, 60-90, >= 90 m): number of GT,
   matched, unmatched GT, recall, unmatched predictions (binned by their own distance),
   the median absolute / relative / signed depth error (depth = z of the gravity
   centre), the median absolute size errors ``(l, h, w)`` and relative size error, the
   heading error (``|wrap(ry_pred - ry_gt)|``, degrees) and the same modulo 180 deg
   (``min(e, 180 - e)``: a box turned round has the same BEV footprint), each as a
   median and the fraction above 30 deg, the projected-centre error (pixels of the
   original image) and, for every depth candidate the model reports (fields
   ``depth_*`` of ``pred_instances_3d`` except ``depth_log_var``, e.g.
   ``depth_direct``, ``depth_ground``), that candidate's depth errors; and the error of
   each edge of the 2D box (the bottom edge is the image cue of a ground contact).
3. **Oracle table** (MonoDLE's error analysis, :func:`oracle_ap`): AP3D (and APBEV)
   |R40 at the protocol's level (KITTI moderate) with the project's KITTI AP code, when
   the matched predictions take the ground truth's depth, projected centre, size,
   heading, or all of them.  The location of a box is the back-projection of its
   projected gravity centre ``(u, v)`` at its (homogeneous) depth with the frame's
   ``cam2img`` (as :func:`monogae.models.coder.decode_boxes` does), so replacing the
   depth keeps ``(u, v)`` (the box moves along its ray) and replacing the centre keeps
   the depth.  The model predicts the observation angle, so a box that moves keeps its
   ``alpha`` (``ry`` follows the new ray); the heading oracle sets ``ry`` to the
   ground truth's.  A new height keeps the gravity centre (the bottom centre moves).
   2D boxes are never replaced.  With every field replaced the box is the GT box.
   Two more figures of the same boxes (:func:`ranking_annos`, :func:`true_positives`):
   the AP when the matched predictions are **ranked** by their 3D IoU with their GT
   (above every unmatched prediction; boxes unchanged: what a perfect confidence
   would give), and how many matched predictions reach the class's 3D IoU threshold.
   Two models with the same count of such boxes can differ by several AP points in
   their ranking alone.  The row ``unmatched removed`` (:func:`matched_only_annos`)
   is the AP without the predictions that match no GT (2D IoU < 0.5 with every GT of
   their class, or a duplicate of a matched one): what the false positives cost.
   :func:`true_positive_breakdown` says what a matched prediction needs to count: the
   share reaching the 3D IoU threshold per bin of its depth error, and how well its
   score sorts the ones that do (AUROC), beside the oracle that knows the depth error.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .evaluate import apply_protocol, evaluate_kitti, parse_iou_settings
from .info_io import load_info_frames, predictions_to_annos, wrap_angle
from .kitti_ap import (KITTI_DIFFICULTIES, OVERALL_DIFFICULTY, DifficultyLevel,
                       clean_data)
from .overlaps import d3_box_overlap, image_box_overlap

__all__ = [
    'DISTANCE_BINS', 'ORACLE_ROWS', 'AnalysisProtocol', 'protocol_from_metric',
    'prediction_record', 'prepare_annos', 'depth_candidate_names', 'match_frame',
    'match_frames', 'error_table', 'error_statistics', 'oracle_annos', 'oracle_ap',
    'candidate_annos', 'candidate_ap', 'matched_ious', 'ranking_annos',
    'matched_only_annos', 'true_positives', 'true_positive_breakdown', 'auroc',
    'DEPTH_ERROR_BINS', 'BOX_EDGES',
    'analyze', 'ground_depth_sensitivity', 'format_error_tables', 'format_oracle_table',
    'bin_label', 'json_safe'
]

DISTANCE_BINS: Tuple[Tuple[float, float], ...] = ((0.0, 30.0), (30.0, 60.0),
                                                  (60.0, 90.0), (90.0, math.inf))
# Oracle rows: what the matched predictions take from their ground truth.
ORACLE_ROWS: Dict[str, Tuple[str, ...]] = {
    'none': (),
    'depth': ('depth', ),
    'center': ('center', ),
    'size': ('size', ),
    'heading': ('heading', ),
    'all': ('depth', 'center', 'size', 'heading'),
}
_FIELDS = ('depth', 'center', 'size', 'heading')
BOX_EDGES = ('left', 'top', 'right', 'bottom')
# bins of the absolute depth error of a matched prediction (m), for the share of them
# that reach the 3D IoU threshold (:func:`true_positive_breakdown`)
DEPTH_ERROR_BINS: Tuple[Tuple[float, float], ...] = (
    (0.0, 0.3), (0.3, 0.6), (0.6, 1.0), (1.0, 1.5), (1.5, 3.0), (3.0, math.inf))
DEFAULT_IOU = dict(Car=0.5, Pedestrian=0.25, Cyclist=0.25)


# ----------------------------------------------------------------------------- protocol
@dataclass
class AnalysisProtocol:
    """What the analysis takes from the evaluator (defaults: RoadsideKittiMetric's).

    Args:
        classes: evaluated classes (None: the dataset's).
        iou_thresholds: one ``{class: IoU}`` setting of the AP (an IoU may be a
            ``(2d, bev, 3d)`` triple, as in the metric).
        level: difficulty level of the oracle AP (KITTI moderate).
        metric: ``'R40'`` or ``'R11'``.
        similar_classes: GT names ignored per class (None: KITTI's).
        class_merge, drop_unmapped_gt, max_distance, roi, bbox_source: the metric's
            protocol (see :func:`.evaluate.apply_protocol`, :func:`predictions_to_annos`).
        match_iou: 2D IoU of the matching.
        stats_level: count only the GT valid at this level in the statistics (None:
            every GT of the class); the others still take part in the matching.
        bins: distance bins ``(lo, hi)``, ``lo <= d < hi``.
        device: overlap device of the AP.
    """
    classes: Optional[List[str]] = None
    iou_thresholds: Mapping = field(default_factory=lambda: dict(DEFAULT_IOU))
    level: DifficultyLevel = KITTI_DIFFICULTIES[1]
    metric: str = 'R40'
    similar_classes: Optional[Mapping[str, Sequence[str]]] = None
    class_merge: Optional[Mapping[str, Sequence[str]]] = None
    drop_unmapped_gt: bool = False
    max_distance: Optional[float] = None
    roi: object = None
    bbox_source: str = 'auto'
    match_iou: float = 0.5
    stats_level: Optional[DifficultyLevel] = None
    bins: Sequence[Tuple[float, float]] = DISTANCE_BINS
    device: str = 'auto'


def _first_setting(iou_thresholds, classes):
    if isinstance(iou_thresholds, Mapping):
        return dict(iou_thresholds)
    if np.isscalar(iou_thresholds):
        return {c: float(iou_thresholds) for c in classes}
    first = list(iou_thresholds)[0]
    if isinstance(first, Mapping):
        return dict(first)
    return {c: float(first) for c in classes}


def protocol_from_metric(metric, level_name: str = 'moderate',
                         **overrides) -> AnalysisProtocol:
    """The :class:`AnalysisProtocol` of a built ``RoadsideKittiMetric`` (first IoU
    setting, its difficulty levels; the oracle level is ``level_name`` when the metric
    has it, else its last level) or ``Rope3DMetric`` (its first IoU for every class,
    no similar classes, unmapped GT dropped, the devkit's pedestrian-heading step is
    not applied).  ``overrides`` set other fields."""
    levels = tuple(getattr(metric, 'levels', KITTI_DIFFICULTIES)) or OVERALL_DIFFICULTY
    level = next((lv for lv in levels if lv.name == level_name), levels[-1])
    rope = type(metric).__name__ == 'Rope3DMetric'
    classes = list(metric.classes) if getattr(metric, 'classes', None) else None
    if classes is None and getattr(metric, 'class_merge', None):
        classes = list(metric.class_merge)
    iou = getattr(metric, 'iou_thresholds', None)
    iou = dict(DEFAULT_IOU) if iou is None else iou
    if isinstance(iou, Mapping) or classes or not np.isscalar(iou) and \
            isinstance(list(iou)[0], Mapping):
        iou = _first_setting(iou, classes or [])
    roi = metric._roi() if hasattr(metric, '_roi') else None
    kw = dict(classes=classes,
              iou_thresholds=iou,
              level=level,
              metric=getattr(metric, 'metric', 'R40'),
              similar_classes={} if rope else getattr(metric, 'similar_classes', None),
              class_merge=getattr(metric, 'class_merge', None),
              drop_unmapped_gt=rope,
              max_distance=getattr(metric, 'max_distance', None),
              roi=roi,
              bbox_source=getattr(metric, 'bbox_source', 'auto'),
              device=getattr(metric, 'device', 'auto'))
    kw.update(overrides)
    return AnalysisProtocol(**kw)


# ------------------------------------------------------------------------ predictions
def _np(x) -> np.ndarray:
    if hasattr(x, 'tensor'):
        x = x.tensor
    if hasattr(x, 'detach'):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _keys(obj) -> List[str]:
    if isinstance(obj, Mapping):
        return list(obj.keys())
    return list(obj.keys()) if hasattr(obj, 'keys') else []


def _get(obj, key, default=None):
    if obj is None:
        return default
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def depth_candidate_names(keys) -> List[str]:
    """Depth candidates among field names: ``depth_*`` except ``depth_log_var``."""
    return sorted(k for k in keys if str(k).startswith('depth_') and k != 'depth_log_var')


def prediction_record(sample) -> dict:
    """One model output (``Det3DDataSample`` or dict with ``sample_idx``,
    ``pred_instances_3d``, optionally ``pred_instances``) as numpy arrays:
    ``sample_idx``, ``bboxes_3d`` (N, 7), ``scores_3d``, ``labels_3d``, ``bboxes``
    (N, 4, when present) and ``candidates`` ``{name: (N,)}`` (see
    :func:`depth_candidate_names`; fields of another length are skipped)."""
    meta = getattr(sample, 'metainfo', None) or {}
    idx = _get(sample, 'sample_idx', None)
    if idx is None:
        idx = meta.get('sample_idx')
    p3 = _get(sample, 'pred_instances_3d')
    if p3 is None:
        raise ValueError(f'sample {idx!r}: pred_instances_3d missing')
    boxes = _np(_get(p3, 'bboxes_3d')).astype(np.float64)
    boxes = boxes.reshape(len(boxes), -1)[:, :7] if boxes.size else np.zeros((0, 7))
    n = len(boxes)
    rec = dict(sample_idx=idx, bboxes_3d=boxes,
               scores_3d=_np(_get(p3, 'scores_3d')).astype(np.float64).reshape(-1),
               labels_3d=_np(_get(p3, 'labels_3d')).astype(np.int64).reshape(-1),
               candidates={})
    for name in depth_candidate_names(_keys(p3)):
        v = _np(_get(p3, name)).astype(np.float64).reshape(-1)
        if len(v) == n:
            rec['candidates'][name] = v
    p2 = _get(sample, 'pred_instances')
    if p2 is not None and _get(p2, 'bboxes') is not None:
        rec['bboxes'] = _np(_get(p2, 'bboxes')).astype(np.float64).reshape(-1, 4)
    return rec


@dataclass
class AnalysisInput:
    """Protocol-filtered GT and detection annos of the evaluated frames; detection
    annos also hold the depth candidates as ``(N,)`` arrays under their names."""
    gts: List[dict]
    dts: List[dict]
    cam2imgs: List[Optional[np.ndarray]]
    names: List[str]
    classes: List[str]
    planes: Optional[List[Optional[np.ndarray]]] = None  # calibrated planes (denorm)


def prepare_annos(records: Sequence[Mapping], ann_file: str,
                  protocol: AnalysisProtocol,
                  dataset_classes: Optional[Sequence[str]] = None) -> AnalysisInput:
    """GT of ``ann_file`` and detection annos of :func:`prediction_record` outputs,
    after the protocol (as ``RoadsideKittiMetric`` collects them)."""
    meta_classes, frames = load_info_frames(ann_file)
    ds_classes = list(dataset_classes) if dataset_classes else meta_classes
    gts, dts, cams, names, planes = [], [], [], [], []
    seen = set()
    for r in records:
        idx = r['sample_idx']
        if idx not in frames:
            raise KeyError(f'prediction for sample_idx {idx!r} has no frame in {ann_file}')
        if idx in seen:
            raise ValueError(f'two predictions for sample_idx {idx!r}')
        seen.add(idx)
        info = frames[idx]
        where = f'{ann_file}: frame {idx!r}'
        pred_2d = {'bboxes': r['bboxes']} if r.get('bboxes') is not None else None
        dt = predictions_to_annos(dict(bboxes_3d=r['bboxes_3d'], scores_3d=r['scores_3d'],
                                       labels_3d=r['labels_3d']), pred_2d, ds_classes,
                                  info.cam2img, info.img_shape, protocol.bbox_source, where)
        for name, v in (r.get('candidates') or {}).items():
            dt[name] = np.asarray(v, dtype=np.float64).reshape(-1)
        gts.append(info.annos)
        dts.append(dt)
        cams.append(info.cam2img)
        planes.append(info.denorm)
        names.append(where)
    fxs = [c[0, 0] if c is not None else None for c in cams]
    gts, dts, _ = apply_protocol(gts, dts, protocol.class_merge, protocol.drop_unmapped_gt,
                                 protocol.roi, fxs, protocol.max_distance, names)
    classes = list(protocol.classes) if protocol.classes else (
        list(protocol.class_merge) if protocol.class_merge else ds_classes)
    return AnalysisInput(gts, dts, cams, names, classes, planes)


# --------------------------------------------------------------------------- matching
def match_frame(gt: Mapping, dt: Mapping, classes: Sequence[str],
                iou_thr: float = 0.5) -> np.ndarray:
    """Greedy per-class matching of one frame by 2D IoU.

    Per class (names compared case-insensitively), the detections in descending
    score order (stable) each take the still unmatched GT of that class with the
    highest 2D IoU, when it is ``>= iou_thr``.

    Returns:
        (M,) int64: the GT index of each detection, -1 when unmatched.
    """
    dt_names = np.char.lower(np.asarray(dt['name'], dtype=str).reshape(-1))
    gt_names = np.char.lower(np.asarray(gt['name'], dtype=str).reshape(-1))
    out = np.full(len(dt_names), -1, dtype=np.int64)
    if not len(dt_names) or not len(gt_names):
        return out
    dt_box = np.asarray(dt['bbox'], dtype=np.float64).reshape(-1, 4)
    gt_box = np.asarray(gt['bbox'], dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(dt['score'], dtype=np.float64).reshape(-1)
    for cls in classes:
        di = np.nonzero(dt_names == cls.lower())[0]
        gi = np.nonzero(gt_names == cls.lower())[0]
        if not len(di) or not len(gi):
            continue
        di = di[np.argsort(-scores[di], kind='stable')]
        iou = image_box_overlap(dt_box[di], gt_box[gi], -1)
        free = np.ones(len(gi), dtype=bool)
        for r, d in enumerate(di):
            cand = np.where(free, iou[r], -np.inf)
            j = int(np.argmax(cand))
            if free[j] and cand[j] >= iou_thr:
                out[d] = gi[j]
                free[j] = False
    return out


def match_frames(gts: Sequence[Mapping], dts: Sequence[Mapping], classes: Sequence[str],
                 iou_thr: float = 0.5) -> List[np.ndarray]:
    """:func:`match_frame` for every frame."""
    if len(gts) != len(dts):
        raise ValueError(f'{len(gts)} GT frames but {len(dts)} detection frames')
    return [match_frame(g, d, classes, iou_thr) for g, d in zip(gts, dts)]


# ------------------------------------------------------------------------- geometry
def _gravity(annos: Mapping) -> np.ndarray:
    loc = np.asarray(annos['location'], dtype=np.float64).reshape(-1, 3).copy()
    h = np.asarray(annos['dimensions'], dtype=np.float64).reshape(-1, 3)[:, 1]
    loc[:, 1] -= h / 2
    return loc


def _project(points: np.ndarray, cam2img: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(uv, w)``: pixels and homogeneous depth (:func:`monogae.ground.project_points`)."""
    from monogae.ground.camera import project_points
    return project_points(points, cam2img)


def _backproject(uv: np.ndarray, w: np.ndarray, cam2img: np.ndarray) -> np.ndarray:
    """``(u, v)`` at homogeneous depth ``w`` -> camera points, with mmdet3d's
    ``points_img2cam`` (the model's decoding)."""
    import torch
    from mmdet3d.structures import points_img2cam
    if len(uv) == 0:
        return np.zeros((0, 3))
    pts = torch.from_numpy(np.concatenate([uv, w[:, None]], 1).astype(np.float64))
    return points_img2cam(pts, torch.from_numpy(np.asarray(cam2img, np.float64))).numpy()


def _need_cam(cam2img, where):
    if cam2img is None:
        raise ValueError(f'{where}: the frame has no cam2img (needed for projected '
                         'centres and the oracle)')
    return np.asarray(cam2img, dtype=np.float64)


def _distance(annos: Mapping) -> np.ndarray:
    loc = np.asarray(annos['location'], dtype=np.float64).reshape(-1, 3)
    return np.hypot(loc[:, 0], loc[:, 2])


def ground_depth_sensitivity(uv: np.ndarray, height: np.ndarray, cam2img: np.ndarray,
                             plane: np.ndarray, dv: float = 0.5, dh: float = 0.05
                             ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How a ground-plane depth moves with the centre's v and the object's height.

    The ground-plane depth of an object (as :meth:`MonoGAEHead.ground_depth`) is the z
    where the ray of its projected gravity centre ``uv`` (N, 2, original pixels) meets
    ``plane`` ``(a, b, c, d)`` (camera frame, normal up) raised by ``-n_y h / 2``.
    Returns ``(z, dz_dv, dz_dh)``, each (N,): that depth at ``uv`` and ``height`` (N,)
    (m), and its central differences per pixel of v (``+-dv``) and per metre of height
    (``+-dh``); NaN where a ray misses the plane.  A centre ``e_v`` px too low moves
    the depth by about ``dz_dv * e_v`` (``dz_dv < 0`` below the horizon: lower is
    nearer), a height ``e_h`` m too large by about ``dz_dh * e_h``.
    """
    from ..ground import backproject_to_plane, normalize_plane
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    h = np.asarray(height, np.float64).reshape(-1)
    n = normalize_plane(np.asarray(plane, np.float64).reshape(4))

    def depth(uv_, h_):
        p = np.broadcast_to(n, (len(h_), 4)).copy()
        p[:, 3] = p[:, 3] + 0.5 * h_ * p[:, 1]  # n.g + d = -n_y h / 2
        _, z, _ = backproject_to_plane(uv_, cam2img, p, fill_value=np.nan)
        return np.asarray(z, np.float64)
    off = np.array([0.0, dv])
    z = depth(uv, h)
    dz_dv = (depth(uv + off, h) - depth(uv - off, h)) / (2 * dv)
    dz_dh = (depth(uv, h + dh) - depth(uv, h - dh)) / (2 * dh)
    return z, dz_dv, dz_dh


# ------------------------------------------------------------------------ statistics
def error_table(gts: Sequence[Mapping], dts: Sequence[Mapping],
                matches: Sequence[np.ndarray], cam2imgs: Sequence[Optional[np.ndarray]],
                classes: Sequence[str], stats_level: Optional[DifficultyLevel] = None,
                names: Optional[Sequence[str]] = None,
                planes: Optional[Sequence[Optional[np.ndarray]]] = None) -> dict:
    """One row per GT object of the evaluated classes (and the unmatched predictions).

    Returns a dict of arrays over the GT objects: ``cls``, ``frame``, ``gt_index``,
    ``dt_index`` (-1 unmatched), ``matched``, ``counted`` (valid at ``stats_level``),
    ``distance``, ``gt_depth``/``pred_depth`` (z of the gravity centre), ``gt_dims``/
    ``pred_dims`` (K, 3) ``(l, h, w)``, ``gt_ry``/``pred_ry``, ``gt_uv``/``pred_uv``
    (K, 2) projected gravity centres, ``gt_bbox``/``pred_bbox`` (K, 4) 2D boxes
    ``(x1, y1, x2, y2)`` (original pixels); ``candidates`` ``{name: (K,)}`` (NaN where
    unmatched or absent); prediction values are NaN for unmatched GT; with ``planes``
    (per frame the calibrated plane ``denorm``, or None) ``dz_dv`` / ``dz_dh``
    (:func:`ground_depth_sensitivity` at the GT's centre and height; NaN without a
    plane) and ``plane_depth`` (that plane's depth at the true centre and height).
    ``unmatched_pred``
    holds ``cls`` and ``distance`` (their own) of the unmatched predictions of the
    evaluated classes.
    """
    cls_lc = {c.lower(): c for c in classes}
    cand_names = sorted({k for d in dts for k in depth_candidate_names(d.keys())})
    rows: Dict[str, list] = {k: [] for k in (
        'cls', 'frame', 'gt_index', 'dt_index', 'matched', 'counted', 'distance',
        'gt_depth', 'pred_depth', 'gt_dims', 'pred_dims', 'gt_ry', 'pred_ry', 'gt_uv',
        'pred_uv', 'score', 'gt_bbox', 'pred_bbox', 'dz_dv', 'dz_dh', 'plane_depth')}
    cand_rows: Dict[str, list] = {k: [] for k in cand_names}
    fp_cls, fp_dist = [], []
    for i, (g, d, m) in enumerate(zip(gts, dts, matches)):
        where = names[i] if names else f'frame {i}'
        g_names = np.asarray(g['name'], dtype=str).reshape(-1)
        d_names = np.asarray(d['name'], dtype=str).reshape(-1)
        g_lc, d_lc = np.char.lower(g_names), np.char.lower(d_names)
        keep = np.array([n in cls_lc for n in g_lc], dtype=bool)
        counted = keep.copy()
        if stats_level is not None and len(g_lc):
            valid = np.zeros(len(g_lc), dtype=bool)
            for c in classes:
                ig, _ = clean_data(g_lc, np.asarray(g['bbox'], np.float64).reshape(-1, 4),
                                   np.asarray(g['occluded'], np.float64).reshape(-1),
                                   np.asarray(g['truncated'], np.float64).reshape(-1),
                                   d_lc, np.asarray(d['bbox'], np.float64).reshape(-1, 4),
                                   c, stats_level, ())
                valid |= ig == 0
            counted &= valid
        gt_of_dt = np.asarray(m, dtype=np.int64).reshape(-1)
        dt_of_gt = np.full(len(g_lc), -1, dtype=np.int64)
        for k, j in enumerate(gt_of_dt):
            if j >= 0:
                dt_of_gt[j] = k
        # unmatched predictions of evaluated classes (and not matched to uncounted GT)
        if len(d_lc):
            d_dist = _distance(d)
            for k in range(len(d_lc)):
                if d_lc[k] in cls_lc and gt_of_dt[k] < 0:
                    fp_cls.append(cls_lc[d_lc[k]])
                    fp_dist.append(d_dist[k])
        gi = np.nonzero(keep)[0]
        if not len(gi):
            continue
        cam = _need_cam(cam2imgs[i], where)
        g_uv, _ = _project(_gravity(g)[gi], cam)
        d_uv = np.full((len(d_lc), 2), np.nan)
        if len(d_lc):
            d_uv, _ = _project(_gravity(d), cam)
        g_loc = np.asarray(g['location'], np.float64).reshape(-1, 3)
        g_dim = np.asarray(g['dimensions'], np.float64).reshape(-1, 3)
        g_ry = np.asarray(g['rotation_y'], np.float64).reshape(-1)
        d_loc = np.asarray(d['location'], np.float64).reshape(-1, 3)
        d_dim = np.asarray(d['dimensions'], np.float64).reshape(-1, 3)
        d_ry = np.asarray(d['rotation_y'], np.float64).reshape(-1)
        d_score = np.asarray(d['score'], np.float64).reshape(-1)
        g_box = np.asarray(g['bbox'], np.float64).reshape(-1, 4)
        d_box = np.asarray(d['bbox'], np.float64).reshape(-1, 4)
        dist = _distance(g)
        plane = planes[i] if planes is not None else None
        if plane is not None:
            sens = ground_depth_sensitivity(g_uv, g_dim[gi, 1], cam, plane)
        else:
            sens = tuple(np.full(len(gi), np.nan) for _ in range(3))
        for r, j in enumerate(gi):
            k = dt_of_gt[j]
            hit = k >= 0
            rows['cls'].append(cls_lc[g_lc[j]])
            rows['frame'].append(i)
            rows['gt_index'].append(j)
            rows['dt_index'].append(k)
            rows['matched'].append(hit)
            rows['counted'].append(bool(counted[j]))
            rows['distance'].append(dist[j])
            rows['gt_depth'].append(g_loc[j, 2])
            rows['gt_dims'].append(g_dim[j])
            rows['gt_ry'].append(g_ry[j])
            rows['gt_uv'].append(g_uv[r])
            rows['pred_depth'].append(d_loc[k, 2] if hit else np.nan)
            rows['pred_dims'].append(d_dim[k] if hit else np.full(3, np.nan))
            rows['pred_ry'].append(d_ry[k] if hit else np.nan)
            rows['pred_uv'].append(d_uv[k] if hit else np.full(2, np.nan))
            rows['score'].append(d_score[k] if hit else np.nan)
            rows['gt_bbox'].append(g_box[j])
            rows['pred_bbox'].append(d_box[k] if hit else np.full(4, np.nan))
            rows['plane_depth'].append(sens[0][r])
            rows['dz_dv'].append(sens[1][r])
            rows['dz_dh'].append(sens[2][r])
            for name in cand_names:
                v = np.asarray(d[name], np.float64).reshape(-1) if name in d else None
                cand_rows[name].append(v[k] if hit and v is not None else np.nan)
    n = len(rows['cls'])
    out = dict(
        cls=np.array(rows['cls'], dtype=str) if n else np.array([], dtype='<U1'),
        frame=np.array(rows['frame'], dtype=np.int64),
        gt_index=np.array(rows['gt_index'], dtype=np.int64),
        dt_index=np.array(rows['dt_index'], dtype=np.int64),
        matched=np.array(rows['matched'], dtype=bool),
        counted=np.array(rows['counted'], dtype=bool),
        distance=np.array(rows['distance'], dtype=np.float64),
        gt_depth=np.array(rows['gt_depth'], dtype=np.float64),
        pred_depth=np.array(rows['pred_depth'], dtype=np.float64),
        gt_dims=np.array(rows['gt_dims'], dtype=np.float64).reshape(n, 3),
        pred_dims=np.array(rows['pred_dims'], dtype=np.float64).reshape(n, 3),
        gt_ry=np.array(rows['gt_ry'], dtype=np.float64),
        pred_ry=np.array(rows['pred_ry'], dtype=np.float64),
        gt_uv=np.array(rows['gt_uv'], dtype=np.float64).reshape(n, 2),
        pred_uv=np.array(rows['pred_uv'], dtype=np.float64).reshape(n, 2),
        score=np.array(rows['score'], dtype=np.float64),
        gt_bbox=np.array(rows['gt_bbox'], dtype=np.float64).reshape(n, 4),
        pred_bbox=np.array(rows['pred_bbox'], dtype=np.float64).reshape(n, 4),
        plane_depth=np.array(rows['plane_depth'], dtype=np.float64),
        dz_dv=np.array(rows['dz_dv'], dtype=np.float64),
        dz_dh=np.array(rows['dz_dh'], dtype=np.float64),
        candidates={k: np.array(v, dtype=np.float64) for k, v in cand_rows.items()},
        unmatched_pred=dict(cls=np.array(fp_cls, dtype=str) if fp_cls else
                            np.array([], dtype='<U1'),
                            distance=np.array(fp_dist, dtype=np.float64)))
    return out


def bin_label(lo: float, hi: float) -> str:
    """``'0-30'``, ..., ``'>90'`` (an open last bin)."""
    if math.isinf(hi):
        return f'>{lo:g}'
    return f'{lo:g}-{hi:g}'


def _median(x: np.ndarray) -> Optional[float]:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else None


def _frac(mask: np.ndarray, n: int) -> Optional[float]:
    return float(np.count_nonzero(mask)) / n if n else None


def _depth_stats(pred: np.ndarray, gt: np.ndarray) -> dict:
    ok = np.isfinite(pred)
    err = pred[ok] - gt[ok]
    return dict(n=int(ok.sum()),
                abs_median_m=_median(np.abs(err)),
                rel_median_pct=_median(100.0 * np.abs(err) / np.abs(gt[ok])),
                bias_median_m=_median(err))


def heading_errors_deg(pred_ry: np.ndarray, gt_ry: np.ndarray) -> Tuple[np.ndarray,
                                                                        np.ndarray]:
    """``(e, e180)``: ``|wrap(pred - gt)|`` in [0, 180] deg and ``min(e, 180 - e)``
    in [0, 90] (the error modulo 180 deg)."""
    e = np.degrees(np.abs(wrap_angle(np.asarray(pred_ry) - np.asarray(gt_ry))))
    return e, np.minimum(e, 180.0 - e)


def _cell_stats(t: dict, sel: np.ndarray, n_unmatched_pred: int,
                heading_thr: float = 30.0) -> dict:
    m = sel & t['matched']
    n_gt, n_m = int(sel.sum()), int(m.sum())
    out = dict(n_gt=n_gt, n_matched=n_m, n_unmatched_gt=n_gt - n_m,
               recall=(n_m / n_gt) if n_gt else None,
               n_unmatched_pred=int(n_unmatched_pred))
    d = _depth_stats(t['pred_depth'][m], t['gt_depth'][m])
    out.update(depth_abs_median_m=d['abs_median_m'], depth_rel_median_pct=d['rel_median_pct'],
               depth_bias_median_m=d['bias_median_m'])
    dim_err = t['pred_dims'][m] - t['gt_dims'][m]
    out['size_abs_median_m'] = dict(zip(('l', 'h', 'w'), (
        _median(np.abs(dim_err[:, k])) for k in range(3))))
    out['size_rel_median_pct'] = _median(
        100.0 * (np.abs(dim_err) / np.abs(t['gt_dims'][m])).mean(1)) if n_m else None
    e, e180 = heading_errors_deg(t['pred_ry'][m], t['gt_ry'][m])
    out.update(heading_median_deg=_median(e), heading_gt30_frac=_frac(e > heading_thr, n_m),
               heading_mod180_median_deg=_median(e180),
               heading_mod180_gt30_frac=_frac(e180 > heading_thr, n_m))
    duv = t['pred_uv'][m] - t['gt_uv'][m]
    out['center_median_px'] = _median(np.linalg.norm(duv, axis=1)) if n_m else None
    # the two image axes apart: u moves a box sideways (z / f metres per pixel), v
    # moves its ground-plane depth (about z^2 / (f h_cam) metres per pixel)
    out['center_u_median_px'] = _median(np.abs(duv[:, 0])) if n_m else None
    out['center_v_median_px'] = _median(np.abs(duv[:, 1])) if n_m else None
    # signed: a bias of v (or of the height) shifts every ground-plane depth one way
    out['center_v_bias_median_px'] = _median(duv[:, 1]) if n_m else None
    # a bias of u points at the horizontal pixel convention (flips, resizes)
    out['center_u_bias_median_px'] = _median(duv[:, 0]) if n_m else None
    # the 2D box's edges (original pixels): the bottom edge is where an object meets
    # the ground, the image cue of its ground-plane depth
    dbox = t['pred_bbox'][m] - t['gt_bbox'][m]
    out['box2d_edge_abs_median_px'] = dict(zip(BOX_EDGES, (
        _median(np.abs(dbox[:, k])) for k in range(4))))
    out['box2d_bottom_bias_median_px'] = _median(dbox[:, 3]) if n_m else None
    out['size_bias_median_m'] = dict(zip(('l', 'h', 'w'), (
        _median(dim_err[:, k]) for k in range(3))))
    out['candidates'] = {k: _depth_stats(v[m], t['gt_depth'][m])
                         for k, v in t['candidates'].items()}
    out['depth_budget'] = _depth_budget(t, m)
    return out


def _depth_budget(t: dict, m: np.ndarray) -> dict:
    """Where a ground-plane depth's error comes from (matched rows ``m``; medians of
    absolute values, m): ``v_part_m`` = dz/dv x the centre's v error, ``h_part_m`` =
    dz/dh x the height error, ``v_h_part_m`` = their sum, ``ground_m`` = the
    ``depth_ground`` candidate's error and ``ground_rest_m`` = what of it the two
    parts leave (the plane map, the linearisation), ``plane_m`` = the calibrated
    plane's own depth error at the true centre and height.  None without planes."""
    sel = m & np.isfinite(t.get('dz_dv', np.full(len(m), np.nan)))
    if not sel.any():
        return dict(n=0, v_part_m=None, h_part_m=None, v_h_part_m=None, ground_m=None,
                    ground_rest_m=None, plane_m=None)
    ev = t['pred_uv'][sel, 1] - t['gt_uv'][sel, 1]
    eh = t['pred_dims'][sel, 1] - t['gt_dims'][sel, 1]
    pv, ph = t['dz_dv'][sel] * ev, t['dz_dh'][sel] * eh
    gz = t['gt_depth'][sel]
    ground = t['candidates'].get('depth_ground')
    eg = ground[sel] - gz if ground is not None else None
    ok = np.isfinite(eg) if eg is not None else None
    return dict(n=int(sel.sum()), v_part_m=_median(np.abs(pv)), h_part_m=_median(np.abs(ph)),
                v_h_part_m=_median(np.abs(pv + ph)),
                ground_m=_median(np.abs(eg[ok])) if eg is not None and ok.any() else None,
                ground_rest_m=_median(np.abs(eg - pv - ph)[ok])
                if eg is not None and ok.any() else None,
                plane_m=_median(np.abs(t['plane_depth'][sel] - gz)))


def error_statistics(table: Mapping, classes: Sequence[str],
                     bins: Sequence[Tuple[float, float]] = DISTANCE_BINS) -> dict:
    """``{cls: {bin label: stats, 'all': stats}}`` of an :func:`error_table`
    (counted GT only).  Stats: ``n_gt``, ``n_matched``, ``n_unmatched_gt``, ``recall``
    (matched / GT), ``n_unmatched_pred``, ``depth_abs_median_m``,
    ``depth_rel_median_pct``, ``depth_bias_median_m`` (median of pred - GT),
    ``size_abs_median_m`` ``{l, h, w}``, ``size_rel_median_pct`` (median over objects
    of the mean relative error of l, h, w), ``heading_median_deg``,
    ``heading_gt30_frac``, ``heading_mod180_median_deg``, ``heading_mod180_gt30_frac``,
    ``center_median_px`` (image distance), ``center_u_median_px`` /
    ``center_v_median_px`` (absolute error along u / v), ``center_v_bias_median_px`` /
    ``center_u_bias_median_px`` (median of pred - GT along v / u),
    ``size_bias_median_m`` ``{l, h, w}`` (median of pred - GT),
    ``box2d_edge_abs_median_px`` ``{left, top, right, bottom}`` (absolute error of
    each edge of the 2D box, original pixels), ``box2d_bottom_bias_median_px``
    (median of pred - GT of the bottom edge) and ``candidates``
    ``{name: {n, abs_median_m, rel_median_pct, bias_median_m}}``; medians are None
    without matched objects."""
    out = {}
    fp = table['unmatched_pred']
    for cls in classes:
        c_sel = (table['cls'] == cls) & table['counted']
        c_fp = fp['cls'] == cls
        per = {}
        for lo, hi in bins:
            sel = c_sel & (table['distance'] >= lo) & (table['distance'] < hi)
            n_fp = int((c_fp & (fp['distance'] >= lo) & (fp['distance'] < hi)).sum())
            per[bin_label(lo, hi)] = _cell_stats(table, sel, n_fp)
        per['all'] = _cell_stats(table, c_sel, int(c_fp.sum()))
        out[cls] = per
    return out


# --------------------------------------------------------------------------- oracle
def _keep_alpha(gc: np.ndarray, dims: np.ndarray, old_loc: np.ndarray,
                old_ry: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Bottom-centre locations and ``ry`` of boxes whose gravity centres moved to ``gc``
    (N, 3), keeping each box's observation angle ``alpha`` along its new ray."""
    alpha = old_ry - np.arctan2(old_loc[:, 0], old_loc[:, 2])
    loc = gc.copy()
    loc[:, 1] += dims[:, 1] / 2
    return loc, wrap_angle(alpha + np.arctan2(gc[:, 0], gc[:, 2]))


def oracle_annos(gts: Sequence[Mapping], dts: Sequence[Mapping],
                 matches: Sequence[np.ndarray], cam2imgs: Sequence[Optional[np.ndarray]],
                 replace: Sequence[str], names: Optional[Sequence[str]] = None) -> List[dict]:
    """Detection annos whose matched predictions take the GT's ``replace`` fields
    (any of ``'depth'``, ``'center'``, ``'size'``, ``'heading'``; module doc);
    unmatched predictions and 2D boxes are unchanged."""
    replace = set(replace)
    bad = replace - set(_FIELDS)
    if bad:
        raise ValueError(f'unknown oracle fields {sorted(bad)}, expected {_FIELDS}')
    out = []
    for i, (g, d, m) in enumerate(zip(gts, dts, matches)):
        d2 = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
        m = np.asarray(m, dtype=np.int64).reshape(-1)
        k = np.nonzero(m >= 0)[0]
        if not len(k) or not replace:
            out.append(d2)
            continue
        j = m[k]
        cam = _need_cam(cam2imgs[i], names[i] if names else f'frame {i}')
        d_loc = np.asarray(d['location'], np.float64).reshape(-1, 3)
        d_dim = np.asarray(d['dimensions'], np.float64).reshape(-1, 3)
        d_ry = np.asarray(d['rotation_y'], np.float64).reshape(-1)
        g_dim = np.asarray(g['dimensions'], np.float64).reshape(-1, 3)
        g_ry = np.asarray(g['rotation_y'], np.float64).reshape(-1)
        p_uv, p_w = _project(_gravity(d)[k], cam)
        g_uv, g_w = _project(_gravity(g)[j], cam)
        uv = g_uv if 'center' in replace else p_uv
        w = g_w if 'depth' in replace else p_w
        gc = _backproject(uv, w, cam)
        dims = g_dim[j] if 'size' in replace else d_dim[k]
        # without the heading oracle: the predicted observation angle along the new ray
        loc, ry = _keep_alpha(gc, dims, d_loc[k], d_ry[k])
        if 'heading' in replace:
            ry = g_ry[j]
        d2['location'] = d_loc.copy()
        d2['location'][k] = loc
        d2['dimensions'] = d_dim.copy()
        d2['dimensions'][k] = dims
        d2['rotation_y'] = d_ry.copy()
        d2['rotation_y'][k] = ry
        d2['alpha'] = wrap_angle(d2['rotation_y'] - np.arctan2(d2['location'][:, 0],
                                                               d2['location'][:, 2]))
        out.append(d2)
    return out


def _ap_per_class(gts, dts, classes, protocol) -> Dict[str, dict]:
    """``{cls: {'AP3D', 'APBEV'}}`` of ``dts`` (percent, at ``protocol.level``, the
    protocol's first IoU setting; ``evaluate_kitti``, the code of the metric)."""
    key_ap = 'AP40' if protocol.metric == 'R40' else 'AP11'
    iou = _first_setting(protocol.iou_thresholds, classes)
    _, raw = evaluate_kitti(gts, dts, classes, iou, metric=protocol.metric,
                            difficulties=(protocol.level, ), eval_types=('bev', '3d'),
                            similar_classes=protocol.similar_classes,
                            device=protocol.device)
    return {cls: dict(AP3D=float(raw[key_ap]['3d'][c, 0, 0]),
                      APBEV=float(raw[key_ap]['bev'][c, 0, 0]))
            for c, cls in enumerate(classes)}


def _boxes_3d(annos: Mapping) -> np.ndarray:
    """(N, 7) ``[x, y, z, l, h, w, ry]`` of KITTI-style annos (the AP code's layout)."""
    return np.concatenate([np.asarray(annos['location'], np.float64).reshape(-1, 3),
                           np.asarray(annos['dimensions'], np.float64).reshape(-1, 3),
                           np.asarray(annos['rotation_y'], np.float64).reshape(-1, 1)], 1)


def matched_ious(gts: Sequence[Mapping], dts: Sequence[Mapping],
                 matches: Sequence[np.ndarray]) -> List[Tuple[np.ndarray, np.ndarray]]:
    """Per frame ``(k, iou)``: the indices of the matched predictions and the 3D IoU of
    each with its matched GT (float64, :func:`.overlaps.d3_box_overlap`, the metric's
    overlap)."""
    out = []
    for g, d, m in zip(gts, dts, matches):
        m = np.asarray(m, dtype=np.int64).reshape(-1)
        k = np.nonzero(m >= 0)[0]
        iou = np.diag(d3_box_overlap(_boxes_3d(d)[k], _boxes_3d(g)[m[k]])) if len(k) \
            else np.zeros(0)
        out.append((k, np.asarray(iou, np.float64)))
    return out


def ranking_annos(gts: Sequence[Mapping], dts: Sequence[Mapping],
                  matches: Sequence[np.ndarray],
                  ious: Optional[Sequence[Tuple[np.ndarray, np.ndarray]]] = None
                  ) -> List[dict]:
    """Detection annos with an oracle ranking: each matched prediction's score becomes
    ``offset + its 3D IoU with the matched GT`` (``offset`` above every score of the
    frames), the unmatched ones keep theirs; boxes unchanged.  ``ious``: the
    :func:`matched_ious` of these frames, when already computed."""
    ious = matched_ious(gts, dts, matches) if ious is None else ious
    top = max([float(np.max(d['score'])) for d in dts if len(d['score'])] + [0.0])
    offset = max(1.0, top) + 1.0
    out = []
    for d, (k, iou) in zip(dts, ious):
        d2 = dict(d)
        score = np.asarray(d['score'], np.float64).reshape(-1).copy()
        score[k] = offset + iou
        d2['score'] = score
        out.append(d2)
    return out


def matched_only_annos(dts: Sequence[Mapping],
                       matches: Sequence[np.ndarray]) -> List[dict]:
    """Detection annos without their unmatched predictions (every per-prediction
    field, i.e. each array whose first dimension is the number of scores, filtered);
    the matched ones unchanged, scores included."""
    out = []
    for d, m in zip(dts, matches):
        n = len(np.asarray(d['score']).reshape(-1))
        keep = np.asarray(m, dtype=np.int64).reshape(-1) >= 0
        if len(keep) != n:
            raise ValueError(f'matched_only_annos: {len(keep)} matches for {n} predictions')
        d2 = {}
        for key, v in d.items():
            a = np.asarray(v) if isinstance(v, (list, tuple, np.ndarray)) else None
            d2[key] = a[keep] if a is not None and a.ndim and a.shape[0] == n else v
        out.append(d2)
    return out


def true_positives(gts: Sequence[Mapping], dts: Sequence[Mapping],
                   matches: Sequence[np.ndarray], classes: Sequence[str],
                   iou_3d: Mapping[str, float],
                   ious: Optional[Sequence[Tuple[np.ndarray, np.ndarray]]] = None
                   ) -> Dict[str, dict]:
    """``{cls: {'matched', 'iou_ok', 'fraction'}}``: matched predictions of each class
    and those whose 3D IoU with their GT reaches ``iou_3d[cls]`` (every GT of the
    class, as the statistics); ``ious`` as in :func:`ranking_annos`."""
    ious = matched_ious(gts, dts, matches) if ious is None else ious
    out = {c: dict(matched=0, iou_ok=0) for c in classes}
    for d, (k, iou) in zip(dts, ious):
        if not len(k):
            continue
        names = np.char.lower(np.asarray(d['name'], dtype=str).reshape(-1))[k]
        for c in classes:
            sel = names == c.lower()
            out[c]['matched'] += int(sel.sum())
            out[c]['iou_ok'] += int((iou[sel] >= iou_3d[c] - 1e-9).sum())
    for v in out.values():
        v['fraction'] = v['iou_ok'] / v['matched'] if v['matched'] else None
    return out


def auroc(scores: np.ndarray, positive: np.ndarray) -> Optional[float]:
    """Area under the ROC curve of ``scores`` (N,) for the boolean labels ``positive``
    (N,): the probability that a random positive scores above a random negative (ties
    count half; Mann-Whitney U with average ranks).  None without positives or
    negatives."""
    from scipy.stats import rankdata
    scores = np.asarray(scores, np.float64).reshape(-1)
    positive = np.asarray(positive, bool).reshape(-1)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if not n_pos or not n_neg:
        return None
    if not np.all(np.isfinite(scores)):
        raise ValueError('auroc: non-finite scores')
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def true_positive_breakdown(gts: Sequence[Mapping], dts: Sequence[Mapping],
                            matches: Sequence[np.ndarray], classes: Sequence[str],
                            iou_3d: Mapping[str, float],
                            ious: Optional[Sequence[Tuple[np.ndarray, np.ndarray]]] = None,
                            depth_error_bins: Sequence[Tuple[float, float]] =
                            DEPTH_ERROR_BINS) -> Dict[str, dict]:
    """What a matched prediction needs to count, per class: ``{cls: {'by_depth_error':
    [{'lo', 'hi', 'n', 'iou_ok', 'fraction'}, ...], 'auroc': {'score',
    'depth_error'}}}``.

    ``by_depth_error``: the matched predictions (every GT of the class, as
    :func:`true_positives`) binned by their absolute depth error ``|z_pred - z_gt|``
    (m, ``depth_error_bins``; ``hi`` None for the open bin) and the share of each bin
    whose 3D IoU with its GT reaches ``iou_3d[cls]``.  ``auroc``: how well the
    prediction's score sorts those that reach it above the others (:func:`auroc`;
    0.5 = no better than chance), beside the same for the oracle ``-|dz|`` (what a
    confidence that knew the depth error would give).  ``ious`` as in
    :func:`ranking_annos`."""
    ious = matched_ious(gts, dts, matches) if ious is None else ious
    acc = {c: dict(dz=[], ok=[], score=[]) for c in classes}
    for g, d, m, (k, iou) in zip(gts, dts, matches, ious):
        if not len(k):
            continue
        m = np.asarray(m, dtype=np.int64).reshape(-1)
        names = np.char.lower(np.asarray(d['name'], dtype=str).reshape(-1))[k]
        dz = (np.asarray(d['location'], np.float64).reshape(-1, 3)[k, 2] -
              np.asarray(g['location'], np.float64).reshape(-1, 3)[m[k], 2])
        score = np.asarray(d['score'], np.float64).reshape(-1)[k]
        for c in classes:
            sel = names == c.lower()
            acc[c]['dz'].append(np.abs(dz[sel]))
            acc[c]['ok'].append(iou[sel] >= iou_3d[c] - 1e-9)
            acc[c]['score'].append(score[sel])
    out = {}
    for c in classes:
        dz = np.concatenate(acc[c]['dz']) if acc[c]['dz'] else np.zeros(0)
        ok = np.concatenate(acc[c]['ok']) if acc[c]['ok'] else np.zeros(0, bool)
        score = np.concatenate(acc[c]['score']) if acc[c]['score'] else np.zeros(0)
        rows = []
        for lo, hi in depth_error_bins:
            sel = (dz >= lo) & (dz < hi)
            n = int(sel.sum())
            rows.append(dict(lo=float(lo), hi=None if math.isinf(hi) else float(hi), n=n,
                             iou_ok=int(ok[sel].sum()),
                             fraction=float(ok[sel].mean()) if n else None))
        out[c] = dict(by_depth_error=rows,
                      auroc=dict(score=auroc(score, ok), depth_error=auroc(-dz, ok)))
    return out


def oracle_ap(gts: Sequence[Mapping], dts: Sequence[Mapping],
              matches: Sequence[np.ndarray], cam2imgs: Sequence[Optional[np.ndarray]],
              classes: Sequence[str], protocol: AnalysisProtocol,
              rows: Mapping[str, Sequence[str]] = ORACLE_ROWS,
              names: Optional[Sequence[str]] = None, ranking: bool = True) -> dict:
    """``{row: {cls: {'AP3D': AP, 'APBEV': AP}}}`` (percent, |R40 by default, at
    ``protocol.level``, the protocol's IoU thresholds; ``evaluate_kitti``, the code of
    ``RoadsideKittiMetric``) for each oracle row (:data:`ORACLE_ROWS`); with
    ``ranking`` also the rows ``'ranking'`` (:func:`ranking_annos`) and
    ``'matched_only'`` (:func:`matched_only_annos`), ``true_positives``
    (:func:`true_positives`) and ``true_positive_breakdown``
    (:func:`true_positive_breakdown`)."""
    iou = _first_setting(protocol.iou_thresholds, classes)
    mo = parse_iou_settings(iou, classes)[0]  # (3, C): bbox, bev, 3d
    out = {}
    for row, fields in rows.items():
        d = oracle_annos(gts, dts, matches, cam2imgs, fields, names) if fields else dts
        out[row] = _ap_per_class(gts, d, classes, protocol)
    iou_3d = {cls: float(mo[2, c]) for c, cls in enumerate(classes)}
    res = dict(rows=out, iou_3d=iou_3d,
               iou_bev={cls: float(mo[1, c]) for c, cls in enumerate(classes)})
    if ranking:
        ious = matched_ious(gts, dts, matches)
        out['ranking'] = _ap_per_class(gts, ranking_annos(gts, dts, matches, ious),
                                       classes, protocol)
        out['matched_only'] = _ap_per_class(gts, matched_only_annos(dts, matches),
                                            classes, protocol)
        res['true_positives'] = true_positives(gts, dts, matches, classes, iou_3d, ious)
        res['true_positive_breakdown'] = true_positive_breakdown(
            gts, dts, matches, classes, iou_3d, ious)
    return res


def candidate_annos(dts: Sequence[Mapping], cam2imgs: Sequence[Optional[np.ndarray]],
                    candidate: str, names: Optional[Sequence[str]] = None) -> List[dict]:
    """Detection annos in which **every** prediction (matched or not) takes its depth
    candidate ``candidate`` as the depth of its gravity centre: the box moves along
    its ray (the projected centre, the size and the observation angle ``alpha`` are
    kept, ``ry`` follows the new ray), as the model would place it with that candidate
    as its depth.  Predictions without a finite positive candidate keep their box.
    No ground truth is used: these are the boxes of a model variant, not an oracle."""
    out = []
    for i, d in enumerate(dts):
        d2 = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
        if candidate not in d:
            raise KeyError(f'{names[i] if names else f"frame {i}"}: the predictions have '
                           f'no depth candidate {candidate!r}')
        z = np.asarray(d[candidate], np.float64).reshape(-1)
        d_loc = np.asarray(d['location'], np.float64).reshape(-1, 3)
        k = np.nonzero(np.isfinite(z) & (z > 0))[0]
        if len(k):
            cam = _need_cam(cam2imgs[i], names[i] if names else f'frame {i}')
            d_dim = np.asarray(d['dimensions'], np.float64).reshape(-1, 3)
            d_ry = np.asarray(d['rotation_y'], np.float64).reshape(-1)
            uv, _ = _project(_gravity(d)[k], cam)
            loc, ry = d_loc.copy(), d_ry.copy()
            loc[k], ry[k] = _keep_alpha(_backproject(uv, z[k], cam), d_dim[k], d_loc[k],
                                        d_ry[k])
            d2['location'], d2['rotation_y'] = loc, ry
            d2['alpha'] = wrap_angle(ry - np.arctan2(loc[:, 0], loc[:, 2]))
        out.append(d2)
    return out


def candidate_ap(gts: Sequence[Mapping], dts: Sequence[Mapping],
                 cam2imgs: Sequence[Optional[np.ndarray]], classes: Sequence[str],
                 protocol: AnalysisProtocol, candidates: Sequence[str],
                 names: Optional[Sequence[str]] = None) -> Dict[str, Dict[str, dict]]:
    """``{candidate: {cls: {'AP3D', 'APBEV'}}}``: the AP when every prediction takes
    that depth candidate as its depth (:func:`candidate_annos`): which candidate the
    fused depth should follow, measured without retraining."""
    return {c: _ap_per_class(gts, candidate_annos(dts, cam2imgs, c, names), classes,
                             protocol) for c in candidates}


# ---------------------------------------------------------------------------- driver
def analyze(gts: Sequence[Mapping], dts: Sequence[Mapping],
            cam2imgs: Sequence[Optional[np.ndarray]], classes: Sequence[str],
            protocol: Optional[AnalysisProtocol] = None,
            names: Optional[Sequence[str]] = None, oracle: bool = True,
            planes: Optional[Sequence[Optional[np.ndarray]]] = None) -> dict:
    """Matching, statistics and the oracle table; a JSON-ready dict:

    ``classes``, ``frames``, ``match_iou``, ``stats_level``, ``distance_bins``
    (``[lo, hi]``, ``hi`` None for the open bin), ``bin_labels``,
    ``depth_candidates``, ``errors`` (:func:`error_statistics`; with ``planes``, the
    frames' calibrated planes, each cell's ``depth_budget`` too) and ``oracle``
    (``metric`` e.g. ``'AP3D_R40_moderate'``, ``level``, ``iou_3d``, ``iou_bev``,
    ``rows`` from :func:`oracle_ap`, ``replaced`` = the fields of each row,
    ``n_matched`` per class) and, with depth candidates, ``candidate_ap``
    (:func:`candidate_ap`).
    """
    protocol = protocol or AnalysisProtocol()
    classes = list(classes)
    matches = match_frames(gts, dts, classes, protocol.match_iou)
    table = error_table(gts, dts, matches, cam2imgs, classes, protocol.stats_level, names,
                        planes)
    res = dict(
        classes=classes, frames=len(gts), match_iou=float(protocol.match_iou),
        stats_level=protocol.stats_level.name if protocol.stats_level else 'all',
        distance_bins=[[float(lo), None if math.isinf(hi) else float(hi)]
                       for lo, hi in protocol.bins],
        bin_labels=[bin_label(lo, hi) for lo, hi in protocol.bins] + ['all'],
        depth_candidates=sorted(table['candidates']),
        errors=error_statistics(table, classes, protocol.bins))
    if oracle:
        o = oracle_ap(gts, dts, matches, cam2imgs, classes, protocol, names=names)
        o.update(metric=f'AP3D_{protocol.metric}_{protocol.level.name}',
                 level=protocol.level.name,
                 replaced=dict({k: list(v) for k, v in ORACLE_ROWS.items()},
                               ranking=['score'], matched_only=['unmatched']),
                 n_matched=_matched_per_class(dts, matches, classes))
        res['oracle'] = o
        if res['depth_candidates']:
            res['candidate_ap'] = candidate_ap(gts, dts, cam2imgs, classes, protocol,
                                               res['depth_candidates'], names)
    return json_safe(res)


def _matched_per_class(dts, matches, classes) -> Dict[str, int]:
    """Matched predictions per class (every GT of the class, counted or not)."""
    out = {c: 0 for c in classes}
    for d, m in zip(dts, matches):
        names = np.char.lower(np.asarray(d['name'], dtype=str).reshape(-1))
        hit = np.asarray(m).reshape(-1) >= 0
        for c in classes:
            out[c] += int((hit & (names == c.lower())).sum())
    return out


def json_safe(x):
    """Nested dicts/lists of numpy values -> plain Python (NaN/inf -> None)."""
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (np.integer, )):
        return int(x)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


# ------------------------------------------------------------------------- printing
def _f(v, fmt='.2f', width=7) -> str:
    if v is None:
        return f'{"-":>{width}}'
    sign, fmt = ('+', fmt[1:]) if fmt.startswith('+') else ('', fmt)
    return f'{v:{sign}{width}{fmt}}'


def _pct(frac, fmt='.1f', width=7) -> str:
    """A fraction as a right-aligned percentage, '-' for None."""
    return f'{"-":>{width}}' if frac is None else f'{f"{100.0 * frac:{fmt}}%":>{width}}'


def _class_bin_rows(res: Mapping, cw: int, cells) -> List[str]:
    """One line per class and distance bin: class, bin and ``cells(stats)``."""
    return [f'{cls:<{cw}}{lab:>7}' + cells(res['errors'][cls][lab])
            for cls in res['classes'] for lab in res['bin_labels']]


def _table(title: str, head: str, rows: List[str]) -> List[str]:
    return ['', title, head, '-' * len(head)] + rows


def format_error_tables(res: Mapping) -> str:
    """The class x distance tables of :func:`analyze` (detection and depth; size,
    heading and centre; 2D box edges; the depth error budget with planes; depth
    candidates when the model has any)."""
    labels = res['bin_labels']
    classes = res['classes']
    cw = max([5] + [len(c) for c in classes]) + 1
    first = f'{"Class":<{cw}}{"Dist":>7}'
    lines = [f'Errors of matched predictions (2D IoU >= {res["match_iou"]:.2f}, greedy by '
             f'score, per class; GT: {res["stats_level"]}; distance = hypot(x, z) of the '
             f'GT bottom centre, m; {res["frames"]} frames)']
    lines += _table(
        'Detection and depth (depth = z of the gravity centre; bias = median of pred - GT)',
        first + f'{"GT":>6}{"match":>6}{"miss":>6}{"recall":>7}{"unm.pred":>9}'
        f'{"|dz| m":>8}{"|dz| %":>8}{"bias m":>8}',
        _class_bin_rows(res, cw, lambda s: (
            f'{s["n_gt"]:6d}{s["n_matched"]:6d}{s["n_unmatched_gt"]:6d}'
            f'{_pct(s["recall"], ".1f", 7)}{s["n_unmatched_pred"]:9d}'
            f'{_f(s["depth_abs_median_m"], ".2f", 8)}'
            f'{_f(s["depth_rel_median_pct"], ".1f", 8)}'
            f'{_f(s["depth_bias_median_m"], "+.2f", 8)}')))
    lines += _table(
        'Size, heading, projected centre (medians; heading % 180: the error modulo 180 '
        'deg; >30: fraction above 30 deg; ctr: the projected centre, image distance and '
        '|du|, |dv| apart, original pixels)',
        first + f'{"match":>6}{"|dl| m":>8}{"|dh| m":>8}{"|dw| m":>8}{"size %":>8}'
        f'{"head deg":>9}{">30":>6}{"%180 deg":>9}{">30":>6}{"ctr px":>8}{"|du|":>6}'
        f'{"|dv|":>6}',
        _class_bin_rows(res, cw, lambda s: (
            f'{s["n_matched"]:6d}' +
            ''.join(_f(s['size_abs_median_m'][k], '.2f', 8) for k in 'lhw') +
            f'{_f(s["size_rel_median_pct"], ".1f", 8)}'
            f'{_f(s["heading_median_deg"], ".1f", 9)}'
            f'{_pct(s["heading_gt30_frac"], ".0f", 6)}'
            f'{_f(s["heading_mod180_median_deg"], ".1f", 9)}'
            f'{_pct(s["heading_mod180_gt30_frac"], ".0f", 6)}'
            f'{_f(s["center_median_px"], ".1f", 8)}'
            f'{_f(s.get("center_u_median_px"), ".1f", 6)}'
            f'{_f(s.get("center_v_median_px"), ".1f", 6)}')))
    if any('box2d_edge_abs_median_px' in res['errors'][c][lab] for c in classes
           for lab in labels):
        lines += _table(
            '2D box edges (median absolute error of each edge, original pixels; bottom '
            'bias: median of pred - GT of the bottom edge)',
            first + f'{"match":>6}' + ''.join(f'{e:>8}' for e in BOX_EDGES) +
            f'{"bottom bias":>13}',
            _class_bin_rows(res, cw, lambda s: (
                f'{s["n_matched"]:6d}' +
                ''.join(_f((s.get('box2d_edge_abs_median_px') or {}).get(e), '.2f', 8)
                        for e in BOX_EDGES) +
                _f(s.get('box2d_bottom_bias_median_px'), '+.2f', 13))))
    if any((res['errors'][c][lab].get('depth_budget') or {}).get('n') for c in classes
           for lab in labels):
        keys = ('v_part_m', 'h_part_m', 'v_h_part_m', 'ground_m', 'ground_rest_m',
                'plane_m')
        lines += _table(
            'Depth error budget of the ground-plane depth (medians of absolute values, m; '
            'linearised at the GT with the frame\'s calibrated plane): v = dz/dv x the '
            'centre\'s v error, h = dz/dh x the height error, ground = the depth_ground '
            'candidate, rest = ground - v - h (the plane map); calib = the calibrated '
            'plane\'s own error at the true centre and height',
            first + f'{"match":>6}{"v":>8}{"h":>8}{"v + h":>8}{"ground":>8}{"rest":>8}'
            f'{"calib":>8}',
            _class_bin_rows(res, cw, lambda s: (
                f'{(s.get("depth_budget") or {}).get("n", 0):6d}' +
                ''.join(_f((s.get('depth_budget') or {}).get(k), '.2f', 8)
                        for k in keys))))
    cands = res.get('depth_candidates') or []
    if cands:
        cwid = max(22, max(len(c) for c in cands) + 2)

        def cell(a, r, b):
            if a is None:
                return f'{"-":>{cwid}}'
            return f'{f"{a:.2f} / {r:.1f} / {b:+.2f}":>{cwid}}'

        def cells(s):
            return cell(s['depth_abs_median_m'], s['depth_rel_median_pct'],
                        s['depth_bias_median_m']) + ''.join(
                cell(*((s['candidates'].get(c) or {}).get(k) for k in (
                    'abs_median_m', 'rel_median_pct', 'bias_median_m'))) for c in cands)
        lines += _table('Depth candidates (|dz| m / |dz| % / bias m of each candidate, '
                        'matched predictions)',
                        first + f'{"final":>{cwid}}' + ''.join(f'{c:>{cwid}}' for c in cands),
                        _class_bin_rows(res, cw, cells))
    return '\n'.join(lines) + '\n'


_ROW_NAMES = {'none': 'none (model)', 'depth': 'depth', 'center': 'projected centre',
              'size': '3D size', 'heading': 'heading', 'all': 'all',
              'ranking': 'ranking by 3D IoU', 'matched_only': 'unmatched removed'}


def format_oracle_table(res: Mapping) -> str:
    """The oracle table of :func:`analyze` (AP3D and APBEV per class)."""
    o = res['oracle']
    classes = res['classes']
    metric = o['metric'].split('_')[1]
    thr = ', '.join(f'{c} {o["iou_3d"][c]:.2f}' for c in classes)
    cw = max([9] + [len(c) + 2 for c in classes])
    lines = [f'Oracle (MonoDLE): AP|{metric} {o["level"]} when the matched predictions '
             f'take the GT value (3D IoU: {thr}; matched: ' +
             ', '.join(f'{c} {o["n_matched"][c]}' for c in classes) + ')']
    first = 18
    g = cw * len(classes)
    lines.append(f'{"":<{first}}{"AP3D":>{g}}  {"APBEV":>{g}}')
    head = f'{"GT replaces":<{first}}' + ''.join(f'{c:>{cw}}' for c in classes) + '  ' + \
        ''.join(f'{c:>{cw}}' for c in classes)
    lines += [head, '-' * len(head)]
    for row, per in o['rows'].items():
        lines.append(f'{_ROW_NAMES.get(row, row):<{first}}' +
                     ''.join(_f(per[c]['AP3D'], '.2f', cw) for c in classes) + '  ' +
                     ''.join(_f(per[c]['APBEV'], '.2f', cw) for c in classes))
    tp = o.get('true_positives')
    if tp:
        lines.append('(ranking by 3D IoU: the matched predictions ranked by their 3D IoU '
                     'with their GT, boxes unchanged; unmatched removed: the predictions '
                     'without a 2D match left out)')
        lines.append('matched predictions with a 3D IoU above the threshold: ' + ', '.join(
            f'{c} {tp[c]["iou_ok"]} of {tp[c]["matched"]}' +
            (f' ({100 * tp[c]["fraction"]:.1f} %)' if tp[c]['fraction'] is not None
             else '') for c in classes))
    br = o.get('true_positive_breakdown')
    if br:
        lines += _format_breakdown(br, classes)
    if res.get('candidate_ap'):
        lines += ['-' * len(head),
                  'Without GT: every prediction takes one depth candidate as its depth']
        for name, per in res['candidate_ap'].items():
            label = 'depth := ' + name[len('depth_'):] if name.startswith('depth_') else name
            lines.append(f'{label:<{first}}' +
                         ''.join(_f(per[c]['AP3D'], '.2f', cw) for c in classes) + '  ' +
                         ''.join(_f(per[c]['APBEV'], '.2f', cw) for c in classes))
    return '\n'.join(lines) + '\n'


def _format_breakdown(br: Mapping, classes: Sequence[str]) -> List[str]:
    """Lines of the :func:`true_positive_breakdown` table (one row per class)."""
    bins = br[classes[0]]['by_depth_error']
    labels = [bin_label(b['lo'], math.inf if b['hi'] is None else b['hi']) for b in bins]
    cw = max([10] + [len(c) + 1 for c in classes])
    width = 14
    lines = ['What a matched prediction needs to count: the share of the matched '
             'predictions whose 3D IoU reaches the threshold, by their depth error '
             '|dz| (m; count in brackets); AUROC: how well the score, and the true '
             '|dz| (oracle), sort those that reach it above the others (0.5: chance)']
    head = f'{"|dz| m":<{cw}}' + ''.join(f'{lab:>{width}}' for lab in labels) + \
        f'{"AUROC score":>13}{"AUROC |dz|":>12}'
    lines += [head, '-' * len(head)]
    for c in classes:
        cells = ''
        for b in br[c]['by_depth_error']:
            cell = '-' if b['fraction'] is None else f'{100 * b["fraction"]:.0f}% ({b["n"]})'
            cells += f'{cell:>{width}}'
        a = br[c]['auroc']
        lines.append(f'{c:<{cw}}{cells}{_f(a["score"], ".3f", 13)}'
                     f'{_f(a["depth_error"], ".3f", 12)}')
    return lines

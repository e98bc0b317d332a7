"""KITTI-protocol average precision (2D, BEV, 3D; R11 and R40) on CPU.

The matching, false-positive counting (with DontCare regions), threshold
selection and precision/recall accumulation are mmdet3d's own numba
functions from ``mmdet3d/evaluation/functional/kitti_utils/eval.py``
(``compute_statistics_jit``, ``fused_compute_statistics``,
``get_thresholds``, ``get_mAP11``, ``get_mAP40``).  This module replaces
only

* the overlap computation (:mod:`.overlaps`: CPU rotated IoU, per frame
  instead of mmdet3d's cross-frame parts), and
* ``clean_data``, generalised from KITTI's hard-coded three classes and
  three difficulties to any class names and difficulty definitions, and
  vectorised over the data set.  With :data:`KITTI_DIFFICULTIES` and
  :data:`KITTI_SIMILAR_CLASSES` it is exactly mmdet3d's ``clean_data``.

Annotations ("annos") are per-frame dicts of numpy arrays in mmdet3d's
KITTI layout, N objects::

    name (N,) str, truncated (N,), occluded (N,), alpha (N,),
    bbox (N, 4) [x1, y1, x2, y2] pixels,
    dimensions (N, 3) [l, h, w] metres,
    location (N, 3) [x, y, z] bottom centre, camera frame,
    rotation_y (N,), score (N,)   (score: detections only)

An object named ``DontCare`` (any case) is a DontCare region: it never
counts as ground truth, and detections inside it (2D overlap over the
detection's area above the threshold) are not false positives in the 2D
metric, as in KITTI.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .overlaps import batched_frame_overlaps

__all__ = [
    'DifficultyLevel', 'KITTI_DIFFICULTIES', 'OVERALL_DIFFICULTY',
    'KITTI_SIMILAR_CLASSES', 'EVAL_TYPES', 'kitti_eval_ap', 'empty_annos',
    'validate_annos', 'clean_data'
]

EVAL_TYPES = ('bbox', 'bev', '3d')
_METRIC_ID = {'bbox': 0, 'bev': 1, '3d': 2}
N_SAMPLE_PTS = 41


@dataclass(frozen=True)
class DifficultyLevel:
    """One difficulty level of the KITTI protocol.

    A ground-truth object of the evaluated class is *ignored* (neither TP
    nor FN; a detection matched to it is not a FP) when its 2D height is
    ``<= min_height`` pixels, its occlusion ``> max_occlusion`` or its
    truncation ``> max_truncation``.  A detection whose 2D height is
    ``< min_height`` is ignored likewise.
    """
    name: str
    min_height: float
    max_occlusion: float
    max_truncation: float


KITTI_DIFFICULTIES: Tuple[DifficultyLevel, ...] = (
    DifficultyLevel('easy', 40, 0, 0.15),
    DifficultyLevel('moderate', 25, 1, 0.3),
    DifficultyLevel('hard', 25, 2, 0.5),
)
# A single level without any height/occlusion/truncation restriction.
OVERALL_DIFFICULTY: Tuple[DifficultyLevel,
                          ...] = (DifficultyLevel('overall', 0, math.inf,
                                                  math.inf), )

# Ground truth of these classes is "ignored" (not FN, and its detections are
# not FP) when evaluating the key class, as in KITTI.
KITTI_SIMILAR_CLASSES: Dict[str, Tuple[str, ...]] = {
    'Car': ('Van', ),
    'Pedestrian': ('Person_sitting', ),
}

_REQUIRED = {
    'gt': ('name', 'truncated', 'occluded', 'alpha', 'bbox', 'dimensions',
           'location', 'rotation_y'),
    'dt':
    ('name', 'alpha', 'bbox', 'dimensions', 'location', 'rotation_y', 'score'),
}


def empty_annos(with_score: bool = True) -> dict:
    """Annotations of a frame without objects."""
    annos = dict(name=np.array([], dtype='<U1'),
                 truncated=np.zeros(0),
                 occluded=np.zeros(0),
                 alpha=np.zeros(0),
                 bbox=np.zeros((0, 4)),
                 dimensions=np.zeros((0, 3)),
                 location=np.zeros((0, 3)),
                 rotation_y=np.zeros(0))
    if with_score:
        annos['score'] = np.zeros(0)
    return annos


def validate_annos(annos: Mapping, kind: str, where: str) -> dict:
    """Check one frame's annotations and return them as float64 arrays.

    Args:
        annos: dict in the layout of the module docstring.
        kind: ``'gt'`` or ``'dt'`` (detections need ``score``).
        where: text naming the frame (file, sample index) for errors.

    Raises:
        ValueError naming ``where`` and the field on a missing field, a
        wrong shape, inconsistent lengths or NaN/inf values.
    """
    out = {}
    for key in _REQUIRED[kind]:
        if key not in annos:
            raise ValueError(f'{where}: annotation field {key!r} missing')
    n = len(annos['name'])
    for key, value in annos.items():
        if key == 'name':
            out[key] = np.asarray(value, dtype=str).reshape(-1)
            continue
        if key not in ('truncated', 'occluded', 'alpha', 'bbox', 'dimensions',
                       'location', 'rotation_y', 'score'):
            out[key] = value
            continue
        arr = np.asarray(value, dtype=np.float64)
        width = {'bbox': 4, 'dimensions': 3, 'location': 3}.get(key)
        arr = arr.reshape(-1, width) if width else arr.reshape(-1)
        if len(arr) != n:
            raise ValueError(f'{where}: field {key!r} has {len(arr)} entries '
                             f'but there are {n} objects')
        if not np.all(np.isfinite(arr)):
            finite = np.isfinite(arr.reshape(n, -1))
            bad = int(np.nonzero(~finite.all(1))[0][0])
            raise ValueError(f'{where}: field {key!r} of object {bad} is '
                             'NaN or infinite')
        out[key] = arr
    if kind == 'gt':
        out.setdefault('score', np.zeros(n))
    return out


def clean_data(
    gt_names: np.ndarray,
    gt_bbox: np.ndarray,
    gt_occluded: np.ndarray,
    gt_truncated: np.ndarray,
    dt_names: np.ndarray,
    dt_bbox: np.ndarray,
    current_class: str,
    level: DifficultyLevel,
    similar_classes: Sequence[str] = ()
) -> Tuple[np.ndarray, np.ndarray]:
    """KITTI ``clean_data`` for any class, vectorised over many objects.

    Args:
        gt_names: (N,) lower-case GT class names.
        gt_bbox: (N, 4) GT 2D boxes.
        gt_occluded, gt_truncated: (N,) GT occlusion and truncation.
        dt_names: (M,) lower-case detection class names.
        dt_bbox: (M, 4) detection 2D boxes.
        current_class: evaluated class (any case).
        level: difficulty level.
        similar_classes: names whose GT is ignored for this class.

    Returns:
        ``ignored_gt`` (N,) int64 and ``ignored_dt`` (M,) int64 with KITTI's
        codes: 0 valid, 1 ignored (matches neither TP nor FP), -1 other
        class.
    """
    cls = current_class.lower()
    similar = [s.lower() for s in similar_classes]
    valid = np.where(gt_names == cls, 1,
                     np.where(np.isin(gt_names, similar), 0, -1))
    height = gt_bbox[:, 3] - gt_bbox[:, 1]
    ignore = ((gt_occluded > level.max_occlusion) |
              (gt_truncated > level.max_truncation) |
              (height <= level.min_height))
    ignored_gt = np.where((valid == 1) & ~ignore, 0,
                          np.where((valid == 0) | ((valid == 1) & ignore), 1,
                                   -1)).astype(np.int64)
    dt_height = np.abs(dt_bbox[:, 3] - dt_bbox[:, 1])
    ignored_dt = np.where(dt_height < level.min_height, 1,
                          np.where(dt_names == cls, 0, -1)).astype(np.int64)
    return ignored_gt, ignored_dt


def _part_bounds(gt_nums: np.ndarray,
                 dt_nums: np.ndarray,
                 max_entries: int = 1 << 16) -> List[Tuple[int, int]]:
    """Consecutive frame ranges whose block matrix stays small."""
    bounds, start, sd, sg = [], 0, 0, 0
    for i, (d, g) in enumerate(zip(dt_nums, gt_nums)):
        if i > start and (sd + d) * (sg + g) > max_entries:
            bounds.append((start, i))
            start, sd, sg = i, 0, 0
        sd += d
        sg += g
    if len(gt_nums):
        bounds.append((start, len(gt_nums)))
    return bounds


def _block_diag(mats: Sequence[np.ndarray]) -> np.ndarray:
    rows = sum(m.shape[0] for m in mats)
    cols = sum(m.shape[1] for m in mats)
    out = np.zeros((rows, cols), dtype=np.float64)
    r = c = 0
    for m in mats:
        out[r:r + m.shape[0], c:c + m.shape[1]] = m
        r += m.shape[0]
        c += m.shape[1]
    return out


def _frame_boxes(annos: Sequence[dict], metric: int) -> List[np.ndarray]:
    if metric == 0:
        return [a['bbox'] for a in annos]
    if metric == 1:
        return [
            np.concatenate([
                a['location'][:, [0, 2]], a['dimensions'][:, [0, 2]],
                a['rotation_y'][:, None]
            ], 1) for a in annos
        ]
    return [
        np.concatenate(
            [a['location'], a['dimensions'], a['rotation_y'][:, None]], 1)
        for a in annos
    ]


def kitti_eval_ap(gt_annos: Sequence[Mapping],
                  dt_annos: Sequence[Mapping],
                  classes: Sequence[str],
                  min_overlaps: np.ndarray,
                  difficulties: Sequence[DifficultyLevel] = KITTI_DIFFICULTIES,
                  eval_types: Sequence[str] = EVAL_TYPES,
                  similar_classes: Optional[Mapping[str,
                                                    Sequence[str]]] = None,
                  compute_aos: bool = False,
                  device: str = 'auto') -> dict:
    """KITTI average precision for any classes and difficulty levels.

    Args:
        gt_annos: per-frame ground-truth annos (module docstring).
        dt_annos: per-frame detections, same length and order.
        classes: evaluated class names (matched case-insensitively).
        min_overlaps: (S, 3, C) IoU thresholds: S settings, for
            ``bbox``/``bev``/``3d``, per class (mmdet3d's layout).
        difficulties: difficulty levels (default KITTI easy/moderate/hard).
        eval_types: subset of ``('bbox', 'bev', '3d')``.
        similar_classes: class -> names ignored for it (default KITTI's
            Van for Car, Person_sitting for Pedestrian).
        compute_aos: also compute average orientation similarity (bbox).
        device: overlap device, ``'cpu'``, ``'cuda'`` or ``'auto'``.

    Returns:
        dict with, per eval type ``t``: ``precision[t]``, ``recall[t]``
        (C, D, S, 41) arrays, ``AP11[t]``/``AP40[t]`` (C, D, S) in percent;
        ``AOS11``/``AOS40`` when ``compute_aos``; ``num_valid_gt`` (C, D).
    """
    from mmdet3d.evaluation.functional.kitti_utils.eval import get_mAP11, get_mAP40

    from .numba_kernels import kernels
    k = kernels()  # mmdet3d's numba kernels, compiled once per machine
    compute_statistics_jit, fused_compute_statistics, get_thresholds = \
        k.compute_statistics_jit, k.fused_compute_statistics, k.get_thresholds

    if len(gt_annos) != len(dt_annos):
        raise ValueError(f'{len(gt_annos)} GT frames but {len(dt_annos)} '
                         'detection frames')
    if len(gt_annos) == 0:
        raise ValueError('no frames to evaluate')
    for t in eval_types:
        if t not in _METRIC_ID:
            raise ValueError(f'unknown eval type {t!r}, expected a subset of '
                             f'{EVAL_TYPES}')
    classes = list(classes)
    min_overlaps = np.asarray(min_overlaps, dtype=np.float64)
    if min_overlaps.ndim != 3 or min_overlaps.shape[1:] != (3, len(classes)):
        raise ValueError('min_overlaps must have shape (S, 3, num_classes='
                         f'{len(classes)}), got {min_overlaps.shape}')
    if similar_classes is None:
        similar_classes = KITTI_SIMILAR_CLASSES
    similar_lc = {k.lower(): list(v) for k, v in similar_classes.items()}

    gts = [
        validate_annos(a, 'gt', f'GT frame {i}')
        for i, a in enumerate(gt_annos)
    ]
    dts = [
        validate_annos(a, 'dt', f'detection frame {i}')
        for i, a in enumerate(dt_annos)
    ]
    gt_nums = np.array([len(a['name']) for a in gts], dtype=np.int64)
    dt_nums = np.array([len(a['name']) for a in dts], dtype=np.int64)
    gt_off = np.concatenate([[0], np.cumsum(gt_nums)])
    dt_off = np.concatenate([[0], np.cumsum(dt_nums)])

    def cat(annos, key, width=None):
        arrs = [a[key] for a in annos]
        if width:
            return np.concatenate([x.reshape(-1, width) for x in arrs], 0)
        return np.concatenate(arrs, 0)

    gt_names = np.char.lower(cat(gts, 'name').astype(str))
    dt_names = np.char.lower(cat(dts, 'name').astype(str))
    gt_bbox, dt_bbox = cat(gts, 'bbox', 4), cat(dts, 'bbox', 4)
    gt_occ, gt_trunc = cat(gts, 'occluded'), cat(gts, 'truncated')
    # mmdet3d's data layouts: GT [bbox, alpha], detections [bbox, alpha,
    # score].
    gt_datas_all = np.concatenate([gt_bbox, cat(gts, 'alpha')[:, None]], 1)
    dt_datas_all = np.concatenate(
        [dt_bbox,
         cat(dts, 'alpha')[:, None],
         cat(dts, 'score')[:, None]], 1)
    is_dc = gt_names == 'dontcare'
    dc_nums = np.array(
        [int(is_dc[gt_off[i]:gt_off[i + 1]].sum()) for i in range(len(gts))],
        dtype=np.int64)
    dc_all = gt_bbox[is_dc].astype(np.float64)
    dc_off = np.concatenate([[0], np.cumsum(dc_nums)])
    n_frames = len(gts)
    parts = _part_bounds(gt_nums, dt_nums)

    num_c, num_d, num_s = len(classes), len(difficulties), len(min_overlaps)
    result: dict = dict(precision={}, recall={}, AP11={}, AP40={})
    num_valid = np.zeros((num_c, num_d), dtype=np.int64)
    for etype in eval_types:
        metric = _METRIC_ID[etype]
        aos_here = compute_aos and metric == 0
        overlaps = batched_frame_overlaps(_frame_boxes(dts, metric),
                                          _frame_boxes(gts, metric),
                                          metric,
                                          device=device)
        overlaps = [
            np.ascontiguousarray(o, dtype=np.float64) for o in overlaps
        ]
        precision = np.zeros((num_c, num_d, num_s, N_SAMPLE_PTS))
        recall = np.zeros_like(precision)
        aos = np.zeros_like(precision)
        for m, cls in enumerate(classes):
            similar = similar_lc.get(cls.lower(), [])
            for lv, level in enumerate(difficulties):
                ig_gt_all, ig_dt_all = clean_data(gt_names, gt_bbox, gt_occ,
                                                  gt_trunc, dt_names, dt_bbox,
                                                  cls, level, similar)
                num_valid_gt = int((ig_gt_all == 0).sum())
                num_valid[m, lv] = num_valid_gt
                for k in range(num_s):
                    min_overlap = float(min_overlaps[k, metric, m])
                    scores = []
                    for i in range(n_frames):
                        g0, g1 = gt_off[i], gt_off[i + 1]
                        d0, d1 = dt_off[i], dt_off[i + 1]
                        if g1 == g0 or d1 == d0:
                            continue
                        rets = compute_statistics_jit(
                            overlaps[i], gt_datas_all[g0:g1],
                            dt_datas_all[d0:d1], ig_gt_all[g0:g1],
                            ig_dt_all[d0:d1], dc_all[dc_off[i]:dc_off[i + 1]],
                            metric, min_overlap, 0.0, False, False)
                        if len(rets[4]):
                            scores.append(rets[4])
                    if not scores or num_valid_gt == 0:
                        continue  # no true positive: AP 0
                    thresholds = np.array(get_thresholds(
                        np.concatenate(scores), num_valid_gt),
                                          dtype=np.float64)
                    pr = np.zeros((len(thresholds), 4))
                    for s, e in parts:
                        g0, g1 = gt_off[s], gt_off[e]
                        d0, d1 = dt_off[s], dt_off[e]
                        fused_compute_statistics(
                            _block_diag(overlaps[s:e]), pr, gt_nums[s:e],
                            dt_nums[s:e], dc_nums[s:e], gt_datas_all[g0:g1],
                            dt_datas_all[d0:d1], dc_all[dc_off[s]:dc_off[e]],
                            ig_gt_all[g0:g1], ig_dt_all[d0:d1], metric,
                            min_overlap, thresholds, aos_here)
                    n_t = len(thresholds)
                    tp, fp, fn = pr[:, 0], pr[:, 1], pr[:, 2]
                    recall[m, lv, k, :n_t] = tp / (tp + fn)
                    precision[m, lv, k, :n_t] = tp / (tp + fp)
                    if aos_here:
                        aos[m, lv, k, :n_t] = pr[:, 3] / (tp + fp)
                    # Interpolation: max over higher recall positions.
                    for arr in (precision, recall, aos):
                        arr[m, lv, k, :n_t] = np.maximum.accumulate(
                            arr[m, lv, k, :n_t][::-1])[::-1]
        result['precision'][etype] = precision
        result['recall'][etype] = recall
        result['AP11'][etype] = get_mAP11(precision)
        result['AP40'][etype] = get_mAP40(precision)
        if aos_here:
            result['AOS11'] = get_mAP11(aos)
            result['AOS40'] = get_mAP40(aos)
    result['num_valid_gt'] = num_valid
    return result

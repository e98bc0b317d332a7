"""Box overlaps with the exact semantics of the KITTI evaluation, on CPU.

mmdet3d's KITTI evaluation (``mmdet3d/evaluation/functional/kitti_utils``)
computes the bird's-eye-view (BEV) overlap of rotated boxes with a
``numba.cuda`` kernel, which fails on machines without a GPU.  This module
provides the same quantities on CPU with mmcv's compiled ``box_iou_rotated``
kernel and keeps mmdet3d's kernel as the GPU path.

Semantics (all boxes in the camera frame, x right, y down, z forward):

* BEV box ``(x, z, l, w, ry)``: centre ``(x, z)`` in the camera x-z plane,
  ``l`` along the heading, ``w`` across, ``ry`` the KITTI rotation about
  camera y.  A corner ``(dx, dz)`` of the axis-aligned box is placed at
  ``(x + cos(ry) dx + sin(ry) dz, z - sin(ry) dx + cos(ry) dz)``, which is
  the convention of mmdet3d's ``rotate_iou`` kernel.  mmcv's kernel rotates
  by ``[[cos a, -sin a], [sin a, cos a]]`` (its ``clockwise=True`` mode), so
  ``a = -ry``.
* 3D box ``(x, y, z, l, h, w, ry)`` with ``(x, y, z)`` the bottom centre; the
  box spans ``[y - h, y]`` along camera y.
* ``criterion`` as in KITTI: ``-1`` intersection over union, ``0`` over the
  area (volume) of the first box, ``1`` over that of the second box, any
  other value the raw intersection.  (mmdet3d's rotated kernel
  ``rotate_iou_gpu_eval`` has 0 and 1 the other way round, because it
  passes the query box first; the KITTI AP only uses -1 and 2 there.  The
  GPU path here swaps them, so both paths follow the rule above.)
"""
from __future__ import annotations

import logging
import math
from typing import Sequence

import numpy as np
import torch

logger = logging.getLogger(__name__)

__all__ = [
    'rotated_bev_intersection', 'bev_box_overlap', 'd3_box_overlap',
    'image_box_overlap', 'gpu_overlaps_available', 'batched_frame_overlaps',
    'aligned_iou_3d'
]

# Pairs per call of mmcv's kernel (bounds the temporary tensors to ~50 MB).
_PAIRS_PER_CALL = 1 << 20


def gpu_overlaps_available() -> bool:
    """True when mmdet3d's numba.cuda rotated-IoU kernel can run on a GPU.

    The CUDA simulator (``NUMBA_ENABLE_CUDASIM=1``) does not count: it is a
    pure-Python reference and far slower than the CPU path.
    """
    try:
        import numba
        from numba import cuda
        if getattr(numba.config, 'ENABLE_CUDASIM', 0):
            return False
        return bool(cuda.is_available())
    except Exception:  # pragma: no cover - any numba/cuda failure means no
        return False


def _check_boxes(boxes: np.ndarray, ncol: int, name: str) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != ncol:
        raise ValueError(f'{name}: expected shape (N, {ncol}), got '
                         f'{boxes.shape}')
    if not np.all(np.isfinite(boxes)):
        raise ValueError(f'{name}: boxes contain NaN or infinite values')
    return boxes


# Pairs whose headings agree (modulo pi) to within this many radians get their BEV
# intersection from the rectangles in a common frame instead of mmcv's polygon kernel,
# which returns a third of the area or so for nearly coincident boxes (mmcv issue
# #2621: a near-perfect prediction scored IoU 0.40); the error of the common-frame
# intersection is of the order of this angle times the box size.
_PARALLEL_TOL = 1e-3


def _bev_pair_intersections(b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """Intersection areas (P,) of aligned pairs of BEV boxes ``(x, z, l, w, ry)``
    (P, 5), float32 torch (mmcv's ``box_iou_rotated(mode='iof', aligned=True)`` times
    the area of the first box, the precision of mmdet3d's CUDA kernel; nearly
    parallel pairs in a common frame, see ``_PARALLEL_TOL``)."""
    from mmcv.ops import box_iou_rotated
    t1, t2 = b1.clone(), b2.clone()
    t1[:, 4] = -t1[:, 4]
    t2[:, 4] = -t2[:, 4]
    out = box_iou_rotated(t1, t2, mode='iof', aligned=True) * (b1[:, 2] * b1[:, 3])
    dang = torch.remainder(b2[:, 4] - b1[:, 4] + math.pi / 2, math.pi) - math.pi / 2
    par = dang.abs() < _PARALLEL_TOL
    if bool(par.any()):
        p1, p2 = b1[par], b2[par]
        c, s = torch.cos(p1[:, 4]), torch.sin(p1[:, 4])
        dx, dz = p2[:, 0] - p1[:, 0], p2[:, 1] - p1[:, 1]
        # box 2's centre along box 1's length and width axes (the convention of the
        # module docstring: the length axis is (cos ry, -sin ry) in (x, z))
        along, across = dx * c - dz * s, dx * s + dz * c

        def overlap(offset, a, b):
            return (torch.minimum(a / 2, offset + b / 2) -
                    torch.maximum(-a / 2, offset - b / 2)).clamp(min=0)
        out[par] = overlap(along, p1[:, 2], p2[:, 2]) * overlap(across, p1[:, 3], p2[:, 3])
    return out


def _pair_intersections(b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Intersection areas of aligned pairs of BEV boxes, (P, 5) x (P, 5)
    (:func:`_bev_pair_intersections` in float32, in chunks)."""
    out = np.empty(len(b1), dtype=np.float64)
    for s in range(0, len(b1), _PAIRS_PER_CALL):
        e = min(s + _PAIRS_PER_CALL, len(b1))
        t1 = torch.from_numpy(b1[s:e].astype(np.float32))
        t2 = torch.from_numpy(b2[s:e].astype(np.float32))
        out[s:e] = _bev_pair_intersections(t1, t2).numpy().astype(np.float64)
    return out


def rotated_bev_intersection(boxes: np.ndarray,
                             qboxes: np.ndarray) -> np.ndarray:
    """Intersection areas of rotated BEV boxes on CPU.

    Args:
        boxes: (N, 5) ``[x, z, l, w, ry]`` in the camera frame (metres, rad).
        qboxes: (K, 5) same layout.

    Returns:
        (N, K) float64 intersection areas (m^2).  Pairs whose bounding
        circles do not touch are 0 without calling the polygon kernel.
    """
    boxes = _check_boxes(boxes, 5, 'boxes')
    qboxes = _check_boxes(qboxes, 5, 'qboxes')
    inter = np.zeros((len(boxes), len(qboxes)), dtype=np.float64)
    if len(boxes) == 0 or len(qboxes) == 0:
        return inter
    r1 = 0.5 * np.hypot(boxes[:, 2], boxes[:, 3])
    r2 = 0.5 * np.hypot(qboxes[:, 2], qboxes[:, 3])
    d2 = ((boxes[:, None, 0] - qboxes[None, :, 0])**2 +
          (boxes[:, None, 1] - qboxes[None, :, 1])**2)
    cand = d2 <= (r1[:, None] + r2[None, :])**2 * (1 + 1e-6) + 1e-9
    ii, jj = np.nonzero(cand)
    if len(ii):
        inter[ii, jj] = _pair_intersections(boxes[ii], qboxes[jj])
    return inter


def _apply_criterion(inter: np.ndarray, area1: np.ndarray, area2: np.ndarray,
                     criterion: int) -> np.ndarray:
    with np.errstate(divide='ignore', invalid='ignore'):
        if criterion == -1:
            out = inter / (area1[:, None] + area2[None, :] - inter)
        elif criterion == 0:
            out = inter / area1[:, None]
        elif criterion == 1:
            out = inter / area2[None, :]
        else:
            return inter
    # Degenerate (zero-area) boxes overlap nothing.
    return np.where(np.isfinite(out), out, 0.0)


def bev_box_overlap(boxes: np.ndarray,
                    qboxes: np.ndarray,
                    criterion: int = -1,
                    device: str = 'cpu') -> np.ndarray:
    """BEV overlap of rotated boxes, the KITTI ``bev_box_overlap``.

    Args:
        boxes: (N, 5) ``[x, z, l, w, ry]`` camera frame.
        qboxes: (K, 5) same layout.
        criterion: -1 IoU, 0 over area of ``boxes``, 1 over area of
            ``qboxes``, other: raw intersection area.
        device: ``'cpu'`` (mmcv kernel), ``'cuda'`` (mmdet3d numba.cuda
            kernel) or ``'auto'`` (cuda when available).

    Returns:
        (N, K) float64.
    """
    if device == 'auto':
        device = 'cuda' if gpu_overlaps_available() else 'cpu'
    if device == 'cuda':
        from mmdet3d.evaluation.functional.kitti_utils.rotate_iou import \
            rotate_iou_gpu_eval
        boxes = _check_boxes(boxes, 5, 'boxes')
        qboxes = _check_boxes(qboxes, 5, 'qboxes')
        if len(boxes) == 0 or len(qboxes) == 0:
            return np.zeros((len(boxes), len(qboxes)))
        # mmdet3d's kernel passes the query box as its first box, so its
        # criterion 0 divides by the area of ``qboxes``: swap 0 and 1 to
        # keep the semantics of this function (and of image_box_overlap).
        crit = {0: 1, 1: 0}.get(criterion, criterion)
        return rotate_iou_gpu_eval(boxes, qboxes, crit).astype(np.float64)
    if device != 'cpu':
        raise ValueError(f"device must be 'cpu', 'cuda' or 'auto', got "
                         f'{device!r}')
    inter = rotated_bev_intersection(boxes, qboxes)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    q = np.asarray(qboxes, dtype=np.float64).reshape(-1, 5)
    return _apply_criterion(inter, b[:, 2] * b[:, 3], q[:, 2] * q[:, 3],
                            criterion)


def _d3_from_bev_inter(boxes: np.ndarray, qboxes: np.ndarray, rinc: np.ndarray,
                       criterion: int) -> np.ndarray:
    """3D overlap from BEV intersections, mmdet3d's ``d3_box_overlap_kernel``.

    Height overlap along camera y (down): each box spans ``[y - h, y]``.
    """
    top = np.minimum(boxes[:, None, 1], qboxes[None, :, 1])
    bottom = np.maximum(boxes[:, None, 1] - boxes[:, None, 4],
                        qboxes[None, :, 1] - qboxes[None, :, 4])
    iw = top - bottom
    inc = np.where((rinc > 0) & (iw > 0), iw * rinc, 0.0)
    vol1 = boxes[:, 3] * boxes[:, 4] * boxes[:, 5]
    vol2 = qboxes[:, 3] * qboxes[:, 4] * qboxes[:, 5]
    return _apply_criterion(inc, vol1, vol2, criterion)


def d3_box_overlap(boxes: np.ndarray,
                   qboxes: np.ndarray,
                   criterion: int = -1,
                   device: str = 'cpu') -> np.ndarray:
    """3D overlap of camera-frame boxes, the KITTI ``d3_box_overlap``.

    Args:
        boxes: (N, 7) ``[x, y, z, l, h, w, ry]``, bottom centre, camera frame.
        qboxes: (K, 7) same layout.
        criterion: as in :func:`bev_box_overlap` (volumes instead of areas).
        device: ``'cpu'``, ``'cuda'`` or ``'auto'`` for the BEV part.

    Returns:
        (N, K) float64.
    """
    boxes = _check_boxes(boxes, 7, 'boxes')
    qboxes = _check_boxes(qboxes, 7, 'qboxes')
    rinc = bev_box_overlap(boxes[:, [0, 2, 3, 5, 6]],
                           qboxes[:, [0, 2, 3, 5, 6]],
                           2,
                           device=device)
    return _d3_from_bev_inter(boxes, qboxes, rinc, criterion)


def aligned_iou_3d(boxes1: torch.Tensor, boxes2: torch.Tensor) -> torch.Tensor:
    """3D IoU of aligned pairs of camera-frame boxes, as torch tensors (no gradient):
    the diagonal of :func:`d3_box_overlap` (same box layout and conventions), on the
    tensors' device, for training targets.

    Args:
        boxes1, boxes2: (P, 7) ``[x, y, z, l, h, w, ry]``, bottom centre, camera
            frame (metres, rad).
    Returns:
        (P,) IoU in [0, 1], float32; 0 for degenerate (zero-volume) boxes.
    """
    if boxes1.shape != boxes2.shape or boxes1.dim() != 2 or boxes1.shape[-1] != 7:
        raise ValueError(f'aligned_iou_3d: expected two (P, 7) tensors, got '
                         f'{tuple(boxes1.shape)} and {tuple(boxes2.shape)}')
    b1, b2 = boxes1.detach().float(), boxes2.detach().float()
    if not len(b1):
        return b1.new_zeros(0)
    inter_bev = _bev_pair_intersections(b1[:, [0, 2, 3, 5, 6]], b2[:, [0, 2, 3, 5, 6]])
    top = torch.minimum(b1[:, 1], b2[:, 1])
    bottom = torch.maximum(b1[:, 1] - b1[:, 4], b2[:, 1] - b2[:, 4])
    inter = inter_bev * (top - bottom).clamp(min=0)
    vol1 = b1[:, 3] * b1[:, 4] * b1[:, 5]
    vol2 = b2[:, 3] * b2[:, 4] * b2[:, 5]
    iou = inter / (vol1 + vol2 - inter)
    return torch.where(torch.isfinite(iou), iou, torch.zeros_like(iou)).clamp(0, 1)


def image_box_overlap(boxes: np.ndarray,
                      qboxes: np.ndarray,
                      criterion: int = -1) -> np.ndarray:
    """Axis-aligned 2D overlap, mmdet3d's numba ``image_box_overlap``.

    Args:
        boxes: (N, 4) ``[x1, y1, x2, y2]`` pixels.
        qboxes: (K, 4).
        criterion: -1 IoU, 0 over area of ``boxes``, 1 over area of
            ``qboxes``.
    """
    from .numba_kernels import kernels
    _kitti_image_box_overlap = kernels().image_box_overlap  # mmdet3d's, cached
    boxes = _check_boxes(boxes, 4, 'boxes')
    qboxes = _check_boxes(qboxes, 4, 'qboxes')
    return _kitti_image_box_overlap(boxes, qboxes, criterion)


def batched_frame_overlaps(dt_boxes: Sequence[np.ndarray],
                           gt_boxes: Sequence[np.ndarray],
                           metric: int,
                           device: str = 'auto') -> list:
    """Per-frame detection x GT overlaps for many frames at once.

    Unlike mmdet3d's ``calculate_iou_partly`` no cross-frame pairs are
    computed; on CPU all candidate pairs of all frames go to mmcv's kernel
    in a few large calls.

    Args:
        dt_boxes: per frame, detections: (Nd, 4) image boxes for
            ``metric=0``, (Nd, 5) BEV boxes ``[x, z, l, w, ry]`` for
            ``metric=1``, (Nd, 7) 3D boxes for ``metric=2``.
        gt_boxes: per frame, ground truth in the same layout.
        metric: 0 (2D IoU), 1 (BEV IoU), 2 (3D IoU).
        device: ``'cpu'``, ``'cuda'`` or ``'auto'``.

    Returns:
        list of (Nd_i, Ng_i) float64 IoU matrices.
    """
    if len(dt_boxes) != len(gt_boxes):
        raise ValueError('dt_boxes and gt_boxes must have the same number of '
                         f'frames, got {len(dt_boxes)} and {len(gt_boxes)}')
    ncol = {0: 4, 1: 5, 2: 7}.get(metric)
    if ncol is None:
        raise ValueError(f'unknown metric {metric} (0: bbox, 1: bev, 2: 3d)')
    dts = [
        _check_boxes(np.asarray(d).reshape(-1, ncol), ncol, 'dt_boxes')
        for d in dt_boxes
    ]
    gts = [
        _check_boxes(np.asarray(g).reshape(-1, ncol), ncol, 'gt_boxes')
        for g in gt_boxes
    ]
    if metric == 0:
        return [image_box_overlap(d, g) for d, g in zip(dts, gts)]
    auto = device == 'auto'
    if auto:
        device = 'cuda' if gpu_overlaps_available() else 'cpu'
    if device == 'cuda':
        fn = bev_box_overlap if metric == 1 else d3_box_overlap
        try:
            return [fn(d, g, -1, device='cuda') for d, g in zip(dts, gts)]
        except Exception as e:  # e.g. a GPU without a usable CUDA toolkit
            if not auto:
                raise
            logger.warning(
                'numba.cuda rotated IoU failed (%s); using the '
                'CPU path', e)
    elif device != 'cpu':
        raise ValueError(f"device must be 'cpu', 'cuda' or 'auto', got "
                         f'{device!r}')

    sel = [0, 1, 2, 3, 4] if metric == 1 else [0, 2, 3, 5, 6]
    # Candidate pairs of every frame (bounding circles touch).
    pair_i, pair_j, frame_of = [], [], []
    for f, (d, g) in enumerate(zip(dts, gts)):
        if len(d) == 0 or len(g) == 0:
            continue
        bd, bg = d[:, sel], g[:, sel]
        r1 = 0.5 * np.hypot(bd[:, 2], bd[:, 3])
        r2 = 0.5 * np.hypot(bg[:, 2], bg[:, 3])
        d2 = ((bd[:, None, 0] - bg[None, :, 0])**2 +
              (bd[:, None, 1] - bg[None, :, 1])**2)
        ii, jj = np.nonzero(d2 <= (r1[:, None] + r2[None, :])**2 * (1 + 1e-6) +
                            1e-9)
        pair_i.append(ii)
        pair_j.append(jj)
        frame_of.append(np.full(len(ii), f, dtype=np.int64))
    rincs = [np.zeros((len(d), len(g))) for d, g in zip(dts, gts)]
    if pair_i:
        fi = np.concatenate(frame_of)
        ii = np.concatenate(pair_i)
        jj = np.concatenate(pair_j)
        d_off = np.cumsum([0] + [len(d) for d in dts])
        g_off = np.cumsum([0] + [len(g) for g in gts])
        all_d = np.concatenate(dts)[:, sel]
        all_g = np.concatenate(gts)[:, sel]
        inter = _pair_intersections(all_d[d_off[fi] + ii],
                                    all_g[g_off[fi] + jj])
        bounds = np.searchsorted(fi, np.arange(len(dts) + 1))
        for f in range(len(dts)):
            s, e = bounds[f], bounds[f + 1]
            if e > s:
                rincs[f][ii[s:e], jj[s:e]] = inter[s:e]
    out = []
    for d, g, rinc in zip(dts, gts, rincs):
        if metric == 1:
            out.append(
                _apply_criterion(rinc, d[:, 2] * d[:, 3], g[:, 2] * g[:, 3],
                                 -1))
        else:
            out.append(_d3_from_bev_inter(d, g, rinc, -1))
    return out

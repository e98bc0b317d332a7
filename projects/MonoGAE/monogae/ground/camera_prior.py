"""The ground a fixed roadside camera sees, measured by the training annotations.

A roadside camera does not move: every training frame of one camera shows the same
ground.  The bottom centres of all annotated objects of its training frames are points
of that ground, many more than the 3-30 of one frame.  Their union, triangulated like
one frame's points (:func:`monogae.ground.refined_ground_map`), is a dense *camera
ground map*: the calibrated plane ``G`` refined wherever objects have stood.  It is a
prior for the plane map of any frame of that camera, a test frame included (the
detector predicts a residual on it, ``MonoGAE(ground_prior='camera_map')``).

Frames: camera frame (x right, y down, z forward, metres); planes ``a x + b y + c z + d
= 0`` with unit normal, ``b < 0``, ``d`` the camera height (``docs/conventions.md``).

* :func:`camera_key` -- the key of a fixed camera: its intrinsics and calibrated plane,
  rounded (frames of one camera share both; a recalibrated camera is a new camera).
* :func:`match_camera` -- the camera of a table that a frame's calibration belongs to
  (the key, else the nearest within a tolerance: calibration files parsed twice may
  round differently).
* :func:`camera_ground_points` -- per camera, the bottom centres of the annotated
  objects of a split (optionally merged per bird's-eye-view cell: the per-cell median,
  which removes the label noise of points that lie close together).
* :func:`points_without_frame` -- the prior points of a training frame: its camera's
  without the frame's own objects (a training frame's prior must not hold its labels).
* :func:`camera_ground_map` -- a camera's map on the stride grid of a network input.
* :func:`save_camera_ground_points` / :func:`load_camera_ground_points` -- the file
  ``tools/create_data.py`` writes next to the info files (training split only).
"""
import logging
import os.path as osp
import pickle
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from .ground_map import refined_ground_map

__all__ = ['camera_key', 'match_camera', 'camera_ground_points', 'merge_bev',
           'points_without_frame', 'camera_ground_map',
           'save_camera_ground_points', 'load_camera_ground_points', 'FORMAT']

#: format tag of the camera ground points file
FORMAT = 'monogae.camera_ground_points.v1'


def camera_key(cam2img, plane) -> str:
    """Key of a fixed camera: ``fx, skew, cx, fy, cy`` (0.01 px) and the unit-normal
    calibrated plane (1e-4), as a string.

    Args:
        cam2img: 3x3, 3x4 or 4x4 projection matrix of the *original* image (before
            any augmentation).
        plane: (4,) calibrated ground plane ``denorm`` (any scale; normalised here).
    """
    cam = np.asarray(cam2img, np.float64)
    if cam.ndim != 2 or cam.shape[0] < 3 or cam.shape[1] < 3:
        raise ValueError(f'camera_key: cam2img must be 3x3, 3x4 or 4x4, got {cam.shape}')
    p = np.asarray(plane, np.float64).reshape(-1)
    if p.shape != (4,) or not np.isfinite(p).all() or not np.linalg.norm(p[:3]) > 0:
        raise ValueError(f'camera_key: plane must be 4 finite numbers with a normal, '
                         f'got {plane!r}')
    p = p / np.linalg.norm(p[:3])
    k = cam[:3, :3]
    vals = [k[0, 0], k[0, 1], k[0, 2], k[1, 1], k[1, 2]]
    # + 0.0 turns -0.0 into 0.0 so that a rounded zero has one spelling
    return ('K ' + ' '.join(f'{round(v, 2) + 0.0:.2f}' for v in vals) + ' G ' +
            ' '.join(f'{round(v, 4) + 0.0:.4f}' for v in p))


def match_camera(table: Mapping[str, Mapping], cam2img, plane, tol_px: float = 0.5,
                 tol_plane: float = 2e-3) -> Optional[str]:
    """The key of ``table`` (:func:`camera_ground_points` or a loaded file) whose camera
    is the one of ``cam2img`` / ``plane``: its :func:`camera_key`, else the entry whose
    intrinsics differ by at most ``tol_px`` pixels and whose unit-normal plane differs
    by at most ``tol_plane`` (normal) and ``100 * tol_plane`` m (height) in every
    component (the closest such entry); None when there is none."""
    key = camera_key(cam2img, plane)
    if key in table:
        return key
    cam = np.asarray(cam2img, np.float64)[:3, :3]
    p = np.asarray(plane, np.float64).reshape(4)
    p = p / np.linalg.norm(p[:3])
    best, best_d = None, np.inf
    for k, v in table.items():
        c2 = np.asarray(v['cam2img'], np.float64)[:3, :3]
        p2 = np.asarray(v['denorm'], np.float64).reshape(4)
        p2 = p2 / np.linalg.norm(p2[:3])
        d_px = np.abs(c2 - cam).max()
        d_n, d_h = np.abs(p2[:3] - p[:3]).max(), abs(p2[3] - p[3])
        if d_px <= tol_px and d_n <= tol_plane and d_h <= 100 * tol_plane:
            d = d_px / tol_px + d_n / tol_plane + d_h / (100 * tol_plane)
            if d < best_d:
                best, best_d = k, d
    return best


def _info_camera(info: Mapping, where: str) -> Tuple[np.ndarray, np.ndarray]:
    try:
        cam = np.asarray(info['images']['CAM2']['cam2img'], np.float64)
    except (KeyError, TypeError):
        raise KeyError(f"{where}: no images['CAM2']['cam2img']") from None
    if info.get('denorm') is None:
        raise KeyError(f"{where}: no 'denorm' (the calibrated ground plane)")
    return cam, np.asarray(info['denorm'], np.float64)


def merge_bev(points: np.ndarray, cell: float) -> np.ndarray:
    """Per-cell median (per coordinate) of ``points`` (N, 3) over a bird's-eye-view
    grid of ``cell`` m in camera x and z: one point per occupied cell, (M, 3) float32;
    ``cell`` 0 returns the points."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if cell <= 0 or len(pts) == 0:
        return pts.astype(np.float32)
    ij = np.floor(pts[:, [0, 2]] / cell).astype(np.int64)
    _, inv = np.unique(ij, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    counts = np.bincount(inv)
    starts = np.cumsum(counts) - counts
    lo, hi = starts + (counts - 1) // 2, starts + counts // 2
    out = np.empty((len(counts), 3))
    for c in range(3):  # sorted by cell, then by value: the middle of each run
        v = pts[np.lexsort((pts[:, c], inv)), c]
        out[:, c] = 0.5 * (v[lo] + v[hi])
    return out.astype(np.float32)


def camera_ground_points(infos: Sequence[Mapping], bev_cell: float = 1.0,
                         logger: Optional[str] = 'current') -> Dict[str, dict]:
    """Per camera, the annotated objects' bottom centres of the frames ``infos``.

    Args:
        infos: mmdet3d 1.x frame infos (``tools/create_data.py``): ``images.CAM2.cam2img``,
            ``denorm``, ``sample_idx`` and ``instances[*].bbox_3d`` (camera frame,
            bottom centre).
        bev_cell: > 0: merge the points of each ``bev_cell`` x ``bev_cell`` m cell of
            the camera's x-z plane into their median (:func:`merge_bev`); 0 keeps every
            point.
        logger: where the count of skipped boxes (non-finite) is logged.

    Returns:
        ``{camera_key: dict(points=(N, 3) float32 (merged), object_points=(K, 3)
        float32, object_frames=(K,) str (the ``sample_idx`` of each object's frame),
        bev_cell, cam2img=(3, 3), denorm=(4,), frames=int, objects=int)}``; a
        training frame's own prior leaves its objects out
        (:func:`points_without_frame`), as a test frame's prior does.
    """
    if not bev_cell >= 0:
        raise ValueError(f'bev_cell must be >= 0, got {bev_cell!r}')
    acc: Dict[str, dict] = {}
    skipped = 0
    for k, info in enumerate(infos):
        sid = info.get('sample_idx', k)
        cam, plane = _info_camera(info, f'frame {sid}')
        key = camera_key(cam, plane)
        entry = acc.setdefault(key, dict(object_points=[], object_frames=[],
                                         cam2img=cam[:3, :3].copy(), denorm=plane.copy(),
                                         frames=0, objects=0, bev_cell=float(bev_cell)))
        entry['frames'] += 1
        for inst in info.get('instances', []) or []:
            box = np.asarray(inst.get('bbox_3d', ()), np.float64).reshape(-1)
            if box.size < 3 or not np.isfinite(box[:3]).all():
                skipped += 1
                continue
            entry['object_points'].append(box[:3])
            entry['object_frames'].append(str(sid))
            entry['objects'] += 1
    for entry in acc.values():
        pts = np.asarray(entry['object_points'], np.float64).reshape(-1, 3)
        entry['object_points'] = pts.astype(np.float32)
        entry['object_frames'] = np.asarray(entry['object_frames'], dtype=str).reshape(-1)
        entry['points'] = merge_bev(pts, bev_cell)
    if skipped and logger is not None:
        from mmengine.logging import print_log
        print_log(f'camera_ground_points: skipped {skipped} boxes with a non-finite '
                  'bottom centre', logger=logger, level=logging.WARNING)
    return acc


def points_without_frame(entry: Mapping, sample_idx) -> np.ndarray:
    """A camera's merged ground points without the objects of frame ``sample_idx``
    (the prior of one of its training frames, which must not contain the frame's own
    labels); the camera's ``points`` when that frame is not among its frames."""
    frames = entry.get('object_frames')
    if frames is None or len(frames) == 0:
        return np.asarray(entry['points'], np.float32)
    own = frames == str(sample_idx)
    if not own.any():
        return np.asarray(entry['points'], np.float32)
    return merge_bev(np.asarray(entry['object_points'])[~own], entry.get('bev_cell', 0.0))


def camera_ground_map(cam2img, plane, points: np.ndarray, img_hw: Sequence[int],
                      stride: int = 16, **kwargs) -> Tuple[np.ndarray, np.ndarray]:
    """A camera's ground map on the stride grid of one network input.

    Args:
        cam2img, plane: the input's projection matrix and calibrated plane (after the
            augmentations, which move ``points`` the same way).
        points: (N, 3) camera-frame ground points of the camera
            (:func:`camera_ground_points`); empty: the map is ``plane``.
        img_hw, stride: the network input and the grid (``monogae.ground.grid_shape``).
        kwargs: triangle checks of :func:`monogae.ground.refined_ground_map`.

    Returns:
        ``(map, refined)``: (Hg, Wg, 4) float32 planes (unit normal, ``b < 0``) and
        (Hg, Wg) bool, True in the cells inside the camera's triangles.
    """
    gmap, mask, _ = refined_ground_map(cam2img, plane,
                                       np.asarray(points, np.float64).reshape(-1, 3),
                                       img_hw, stride=stride, mask_global=True, **kwargs)
    return gmap, mask


def save_camera_ground_points(path: str, table: Mapping[str, Mapping],
                              meta: Optional[Mapping] = None) -> None:
    """Write :func:`camera_ground_points`' table (pickle with a format tag)."""
    out = dict(format=FORMAT, meta=dict(meta or {}),
               cameras={k: dict(points=np.asarray(v['points'], np.float32).reshape(-1, 3),
                                object_points=np.asarray(v.get('object_points', ()),
                                                         np.float32).reshape(-1, 3),
                                object_frames=np.asarray(v.get('object_frames', ()),
                                                         dtype=str).reshape(-1),
                                bev_cell=float(v.get('bev_cell', 0.0)),
                                cam2img=np.asarray(v['cam2img'], np.float64)[:3, :3],
                                denorm=np.asarray(v['denorm'], np.float64).reshape(4),
                                frames=int(v['frames']), objects=int(v['objects']))
                        for k, v in table.items()})
    with open(path, 'wb') as f:
        pickle.dump(out, f, protocol=pickle.HIGHEST_PROTOCOL)


def load_camera_ground_points(path: str) -> Dict[str, dict]:
    """Read a file of :func:`save_camera_ground_points`; clear errors naming the file
    and the field."""
    if not osp.isfile(path):
        raise FileNotFoundError(f'camera ground points file {path} not found (written by '
                                'tools/create_data.py next to the info files)')
    try:
        with open(path, 'rb') as f:
            data = pickle.load(f)
    except Exception as err:  # truncated or not a pickle
        raise ValueError(f'{path}: cannot read the camera ground points: {err}') from err
    if not isinstance(data, dict) or data.get('format') != FORMAT:
        raise ValueError(f'{path}: not a camera ground points file (format must be '
                         f'{FORMAT!r})')
    cams = data.get('cameras')
    if not isinstance(cams, dict):
        raise ValueError(f'{path}: field "cameras" must be a dict')
    for key, v in cams.items():
        pts = np.asarray(v.get('points', ()), np.float64) if isinstance(v, dict) else None
        if pts is None or pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f'{path}: cameras[{key!r}].points must be (N, 3)')
        if not np.isfinite(pts).all():
            raise ValueError(f'{path}: cameras[{key!r}].points has non-finite values')
        obj = np.asarray(v.get('object_points', np.zeros((0, 3))), np.float64)
        frames = np.asarray(v.get('object_frames', ()), dtype=str).reshape(-1)
        if obj.ndim != 2 or obj.shape[1] != 3 or len(frames) != len(obj):
            raise ValueError(f'{path}: cameras[{key!r}].object_points must be (K, 3) with '
                             'one object_frames entry each')
        if not np.isfinite(obj).all():
            raise ValueError(f'{path}: cameras[{key!r}].object_points has non-finite values')
        for field in ('cam2img', 'denorm'):
            if field not in v:
                raise ValueError(f'{path}: cameras[{key!r}] has no {field}')
    return cams

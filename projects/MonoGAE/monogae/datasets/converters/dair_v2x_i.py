"""DAIR-V2X-I (single-infrastructure-side) -> mmdet3d 1.x info files.

Raw layout (``--root``)::

    data_info.json                       list of frames (paths below, relative)
    image/{id}.jpg
    calib/camera_intrinsic/{id}.json     cam_K: 9 numbers, row-major
    calib/virtuallidar_to_camera/{id}.json   rotation 3x3, translation 3x1
    label/camera/{id}.json               list of objects (virtual-LiDAR frame, z up)

Boxes: ``3d_location`` is the box centre in the virtual-LiDAR frame, ``rotation`` the
yaw about its z axis (``l`` along x at yaw 0).  They are converted with the
orthonormalised extrinsic (SVD projection; DAIR-V2X-I rotations are known to be
non-orthonormal, determinants down to ~0.81): the bottom centre is the centre minus
``h/2`` along LiDAR z, ``ry`` comes from the heading transformed into the camera frame.

Ground plane ``denorm``: ``extrinsic`` (default) = the virtual-LiDAR ``z = 0`` plane in
the camera frame; ``fit`` = a robust plane fit (``monogae.ground.plane.fit_plane``) to the
annotated bottom centres of all labelled frames (all converted splits) that share the
same extrinsics -- note that this uses the val labels for the val frames' plane.
"""
from __future__ import annotations

import hashlib
import json
import os.path as osp
import time
from collections import OrderedDict, defaultdict
from typing import Dict, List, Optional, Sequence

import numpy as np

from ..geometry import (lidar_boxes_to_camera, make_transform, nearest_rotation, pad_cam2img,
                        plane_from_extrinsic)
from .common import (ConversionError, FrameResult, SkipFrame, Summary, as_float, build_instance,
                     check_box, check_box2d, finish_conversion, finish_frame, image_size,
                     load_json, run_frames)

DATASET = 'dair_v2x_i'
CLASSES = ('Car', 'Pedestrian', 'Cyclist')
# fine DAIR-V2X types -> evaluated classes (DAIR-V2X benchmark grouping)
FINE_TO_CLASS = {
    'car': 'Car', 'truck': 'Car', 'van': 'Car', 'bus': 'Car',
    'pedestrian': 'Pedestrian',
    'cyclist': 'Cyclist', 'tricyclist': 'Cyclist', 'motorcyclist': 'Cyclist',
}
# splits whose frames must have a label file (a missing one skips the frame); frames of
# the catch-all 'all' split (no split file) may lack labels; 'test' frames have none
LABELLED_SPLITS = ('train', 'val', 'trainval')
OPTIONAL_LABEL_SPLITS = ('all',)
FIT_THRESHOLD = 0.25  # m, inlier distance of the ground fit (roads are not flat)
FIT_MIN_POINTS = 10


def frame_id_of(entry: dict, index: int) -> str:
    path = entry.get('image_path')
    if not isinstance(path, str) or not path:
        raise ValueError(f'data_info.json entry {index}: no "image_path"')
    return osp.splitext(osp.basename(path))[0]


def _path(root: str, entry: dict, keys: Sequence[str], default: str) -> str:
    for k in keys:
        v = entry.get(k)
        if isinstance(v, str) and v:
            return osp.join(root, v)
    return osp.join(root, default)


def _read_intrinsics(path: str) -> np.ndarray:
    d = load_json(path, 'calib')
    try:
        k = d['cam_K']
        if len(k) != 9:
            raise ValueError(f'cam_K has {len(k)} values, expected 9')
        k = np.array([as_float(v, 'cam_K') for v in k]).reshape(3, 3)
    except (KeyError, TypeError, ValueError) as err:
        raise SkipFrame('malformed_calib', path, f'cam_K: {err}') from None
    if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise SkipFrame('malformed_calib', path, f'cam_K not a valid intrinsic matrix: {k.tolist()}')
    return k


def _read_extrinsics(path: str):
    d = load_json(path, 'calib')
    try:
        m = np.array([[as_float(v, 'rotation') for v in row] for row in d['rotation']])
        t = np.array([as_float(v[0] if isinstance(v, (list, tuple)) else v, 'translation')
                      for v in d['translation']])
        if m.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f'rotation {m.shape} / translation {t.shape}, expected 3x3 / 3')
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise SkipFrame('malformed_calib', path, f'rotation/translation: {err}') from None
    if not np.all(np.isfinite(t)):
        raise SkipFrame('malformed_calib', path, 'translation contains NaN/inf')
    try:
        r, dev, det = nearest_rotation(m)
    except ValueError as err:
        raise SkipFrame('bad_extrinsic', path, str(err)) from None
    key = hashlib.sha1(np.round(np.concatenate([m.ravel(), t]), 6).tobytes()).hexdigest()[:16]
    return m, r, t, dev, det, key


def _parse_object(obj, where: str):
    """-> (fine_type, center (3,), dims_lwh (3,), yaw, box2d (4,), trunc_state, occ_state)."""
    if not isinstance(obj, dict):
        raise ValueError(f'{where}: object is not a dict')
    try:
        fine = str(obj['type'])
        dims = obj['3d_dimensions']
        loc = obj['3d_location']
        b2 = obj['2d_box']
        lwh = np.array([as_float(dims['l'], 'l'), as_float(dims['w'], 'w'), as_float(dims['h'], 'h')])
        c = np.array([as_float(loc['x'], 'x'), as_float(loc['y'], 'y'), as_float(loc['z'], 'z')])
        yaw = as_float(obj['rotation'], 'rotation')
        box2d = np.array([as_float(b2[k], k) for k in ('xmin', 'ymin', 'xmax', 'ymax')])
        trunc = int(round(as_float(obj.get('truncated_state', 0), 'truncated_state')))
        occ = int(round(as_float(obj.get('occluded_state', 0), 'occluded_state')))
    except (KeyError, TypeError) as err:
        raise ValueError(f'{where}: missing or malformed field {err}') from None
    if trunc not in (0, 1, 2) or occ not in (0, 1, 2):
        raise ValueError(f'{where}: truncated_state/occluded_state {trunc}/{occ} not in 0/1/2')
    return fine, c, lwh, yaw, box2d, trunc, occ


def convert_frame(task) -> FrameResult:
    """Convert one frame; ``task = (root, out, split, frame_id, entry, labelled)``."""
    root, out, split, fid, entry, labelled = task
    res = FrameResult(split=split, frame_id=fid, labelled=bool(labelled))
    try:
        img_path = _path(root, entry, ('image_path',), f'image/{fid}.jpg')
        w, h = image_size(img_path)
        k = _read_intrinsics(_path(root, entry, ('calib_camera_intrinsic_path',),
                                   f'calib/camera_intrinsic/{fid}.json'))
        m, r, t, dev, det, key = _read_extrinsics(_path(
            root, entry, ('calib_virtuallidar_to_camera_path',),
            f'calib/virtuallidar_to_camera/{fid}.json'))
        res.rotation_dev, res.rotation_det, res.extrinsic_key = dev, det, key
        plane = plane_from_extrinsic(r, t)
        if plane[1] > 0:  # virtual-LiDAR z pointing down: flip to the b < 0 convention
            plane = -plane
            res.plane_flipped = True
        objs = []
        label_path = None
        if labelled:
            label_path = _path(root, entry, ('label_camera_std_path', 'label_camera_path'),
                               f'label/camera/{fid}.json')
            if labelled == 'optional' and not osp.isfile(label_path):
                labelled = False
                res.labelled = False
            else:
                objs = load_json(label_path, 'label')
            if not isinstance(objs, list):
                raise SkipFrame('malformed_json', label_path, 'expected a list of objects')
    except SkipFrame as s:
        res.frame_skip = (s.reason, s.file, s.detail)
        return res

    cam2img = pad_cam2img(k)
    instances, boxes, boxes2d, names = [], [], [], []
    for j, obj in enumerate(objs):
        where = f'{label_path}[{j}]'
        try:
            fine, c, lwh, yaw, box2d, trunc, occ = _parse_object(obj, where)
        except ValueError as err:
            res.obj_skips.append(('malformed_object', label_path, str(err)))
            continue
        cls = FINE_TO_CLASS.get(fine.lower())
        if cls is None:
            res.ignored[fine] += 1
            continue
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(lwh)) and np.isfinite(yaw)):
            res.obj_skips.append(('nan', label_path, where))
            continue
        if np.any(lwh <= 0):
            res.obj_skips.append(('non_positive_size', label_path, where))
            continue
        box = lidar_boxes_to_camera(c[None], lwh[None], np.array([yaw]), r, t)[0]
        reason = check_box(box) or check_box2d(box2d, (w, h))
        if reason is not None:
            res.obj_skips.append((reason, label_path, where))
            continue
        # DAIR-V2X-I truncation is a state (0 none, 1 horizontal, 2 vertical), stored as
        # such; for the difficulty a truncated object counts as 50 % truncated ("hard").
        instances.append(build_instance(box, box2d, CLASSES.index(cls), fine, float(trunc), occ,
                                        cam2img, h, difficulty_truncation=0.0 if trunc == 0 else 0.5))
        boxes.append(box)
        boxes2d.append(box2d)
        names.append(cls)

    sample_idx = int(fid) if fid.isdigit() else fid
    return finish_frame(res, instances, boxes, boxes2d, names, cam2img, (w, h), plane, sample_idx,
                        osp.relpath(img_path, out), make_transform(r, t))


def _load_split_file(path: str) -> Dict[str, List[str]]:
    if not osp.isfile(path):
        raise ConversionError(f'--split-file {path} does not exist')
    try:
        with open(path) as f:
            d = json.load(f)
    except ValueError as err:
        raise ConversionError(f'--split-file {path} is not valid JSON: {err}') from None
    if not isinstance(d, dict) or not all(isinstance(v, list) for v in d.values()):
        raise ConversionError(f'--split-file {path}: expected {{"train": [...], "val": [...], '
                              f'"test": [...]}}')
    return {k: [str(i) for i in v] for k, v in d.items()}


def _fit_planes(results: List[FrameResult], summary: Summary) -> None:
    """Replace each frame's denorm by a robust fit per extrinsic group."""
    from monogae.ground.plane import fit_plane
    groups: Dict[str, List[FrameResult]] = defaultdict(list)
    for r in results:
        if r.info is not None:
            groups[r.extrinsic_key].append(r)
    n_fit = n_fallback = 0
    for key in sorted(groups):
        members = groups[key]
        pts = [r.bottoms for r in members if r.labelled and r.bottoms is not None and len(r.bottoms)]
        pts = np.concatenate(pts) if pts else np.zeros((0, 3))
        if len(pts) < FIT_MIN_POINTS:
            n_fallback += 1
            continue
        ref = np.asarray(members[0].info['denorm'])
        try:
            plane, _ = fit_plane(pts, threshold=FIT_THRESHOLD, reference=ref, seed=0)
        except ValueError:
            n_fallback += 1
            continue
        n_fit += 1
        for r in members:
            r.info['denorm'] = [float(v) for v in plane]
    summary.notes.append(f'ground fit: {n_fit} extrinsic groups fitted, {n_fallback} kept the '
                         f'extrinsic plane (< {FIT_MIN_POINTS} bottom centres or no fit)')


def convert_dair_v2x_i(root: str, out: Optional[str] = None, split_file: Optional[str] = None,
                       workers: int = 4, ground: str = 'extrinsic',
                       splits: Optional[Sequence[str]] = None, log=print) -> Summary:
    """Convert a DAIR-V2X-I root to ``{out}/dair_v2x_i_infos_{split}.pkl``.

    Args:
        root: the ``single-infrastructure-side`` folder.
        out: output folder (default ``root``); ``img_path`` is relative to it.
        split_file: official split JSON ``{"train": [...], "val": [...], "test": [...]}``;
            without it all frames go to one ``all`` split.
        ground: ``'extrinsic'`` or ``'fit'`` (module doc).
        splits: subset of the split names to convert (default: all in the file).

    Returns:
        The :class:`Summary` (also printed through ``log`` and written as JSON).
    """
    if ground not in ('extrinsic', 'fit'):
        raise ConversionError(f"--ground must be 'extrinsic' or 'fit', got {ground!r}")
    if not osp.isdir(root):
        raise ConversionError(f'--root {root} is not a directory')
    info_path = osp.join(root, 'data_info.json')
    if not osp.isfile(info_path):
        raise ConversionError(f'--root {root} does not look like a DAIR-V2X-I '
                              f'single-infrastructure-side folder: {info_path} is missing')
    try:
        with open(info_path) as f:
            data_info = json.load(f)
    except ValueError as err:
        raise ConversionError(f'{info_path} is not valid JSON: {err}') from None
    if not isinstance(data_info, list):
        raise ConversionError(f'{info_path}: expected a list of frames')
    out = out or root
    entries: Dict[str, dict] = OrderedDict()
    for i, e in enumerate(data_info):
        try:
            entries[frame_id_of(e, i)] = e
        except (ValueError, AttributeError) as err:
            log(f'[create_data] skipping {info_path} entry {i}: {err}')
    split_ids = (_load_split_file(split_file) if split_file
                 else {'all': list(entries.keys())})
    if splits:
        missing = [s for s in splits if s not in split_ids]
        if missing:
            raise ConversionError(f'splits {missing} not in {split_file or "(no split file)"}: '
                                  f'{sorted(split_ids)}')
        split_ids = {s: split_ids[s] for s in splits}

    summary = Summary('DAIR-V2X-I', CLASSES, ground)
    tasks, listed = [], {}
    for split, ids in split_ids.items():
        listed[split] = len(ids)
        labelled = True if split in LABELLED_SPLITS else (
            'optional' if split in OPTIONAL_LABEL_SPLITS else False)
        n_missing = 0
        for fid in ids:
            if fid not in entries:
                n_missing += 1
                continue
            tasks.append((root, out, split, fid, entries[fid], labelled))
        if n_missing:
            summary.notes.append(f'{split}: {n_missing} frames of the split file are not in '
                                 f'data_info.json')
    if not tasks:
        raise ConversionError(f'no frame of the split(s) {list(split_ids)} is listed in {info_path}')
    t0 = time.time()
    results = run_frames(convert_frame, tasks, workers, desc='DAIR-V2X-I')
    if ground == 'fit':
        _fit_planes(results, summary)
    return finish_conversion(results, summary, t0, out, DATASET, listed, CLASSES, 'DAIR-V2X-I',
                             'single-infrastructure-side', dict(ground=ground), log)

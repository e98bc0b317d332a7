"""Rope3D -> mmdet3d 1.x info files.

Raw layout (``--root``)::

    training/{calib,denorm,label_2}/{id}.txt   training/train.txt
    validation/{calib,denorm,label_2}/{id}.txt validation/val.txt
    training-image_2/{id}.jpg|png   (or split over training-image_2a ... _2d)
    validation-image_2/{id}.jpg|png

``calib``: one line ``P2: <12 numbers>``; ``denorm``: ``a b c d`` (ground plane in the
camera frame); ``label_2``: KITTI's 15 fields (optionally a 16th score) with lower-case
types, location = bottom centre in the camera frame, angles possibly outside
[-pi, pi] (wrapped).  Invalid objects with all-zero location and size (present in the
real labels) are skipped and counted.  The homologous split = official training /
validation.
"""
from __future__ import annotations

import os
import os.path as osp
import re
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from ..geometry import normalize_plane, pad_cam2img
from .common import (ConversionError, FrameResult, SkipFrame, Summary, build_instance, check_box,
                     check_box2d, finish_conversion, finish_frame, image_size, run_frames)

DATASET = 'rope3d'
CLASSES = ('Car', 'Big_Vehicle', 'Pedestrian', 'Cyclist')
FINE_TO_CLASS = {
    'car': 'Car', 'van': 'Car',
    'truck': 'Big_Vehicle', 'bus': 'Big_Vehicle',
    'cyclist': 'Cyclist', 'motorcyclist': 'Cyclist', 'tricyclist': 'Cyclist',
    'pedestrian': 'Pedestrian', 'barrow': 'Pedestrian',
}
SPLITS = {'train': ('training', 'train.txt'), 'val': ('validation', 'val.txt')}
IMAGE_EXTS = ('.jpg', '.png', '.jpeg')


def _read_lines(path: str, what: str) -> List[str]:
    if not osp.isfile(path):
        raise SkipFrame(f'missing_{what}', path)
    try:
        with open(path) as f:
            return [ln.strip() for ln in f.read().splitlines() if ln.strip()]
    except UnicodeDecodeError as err:
        raise SkipFrame(f'malformed_{what}', path, str(err)) from None


def _read_p2(path: str) -> np.ndarray:
    for ln in _read_lines(path, 'calib'):
        if ln.startswith('P2:'):
            try:
                vals = np.array([float(v) for v in ln[3:].split()])
            except ValueError as err:
                raise SkipFrame('malformed_calib', path, str(err)) from None
            if vals.size != 12 or not np.all(np.isfinite(vals)):
                raise SkipFrame('malformed_calib', path, f'P2 needs 12 finite numbers, got {vals.size}')
            p = vals.reshape(3, 4)
            if p[0, 0] <= 0 or p[1, 1] <= 0:
                raise SkipFrame('malformed_calib', path, 'P2 focal lengths must be positive')
            return p
    raise SkipFrame('malformed_calib', path, 'no "P2:" line')


def _read_denorm(path: str):
    lines = _read_lines(path, 'denorm')
    try:
        vals = [float(v) for v in lines[0].split()] if lines else []
        plane = normalize_plane(vals)
    except ValueError as err:
        raise SkipFrame('malformed_denorm', path, str(err)) from None
    raw_b = vals[1]
    return plane, raw_b > 0


def convert_frame(task) -> FrameResult:
    """Convert one frame; ``task = (root, out, split, split_dir, frame_id, image_rel,
    sample_idx)`` with ``image_rel`` relative to ``root`` (or None when not found)."""
    root, out, split, split_dir, fid, image_rel, sample_idx = task
    res = FrameResult(split=split, frame_id=fid)
    base = osp.join(root, split_dir)
    label_path = osp.join(base, 'label_2', f'{fid}.txt')
    try:
        if image_rel is None:
            raise SkipFrame('missing_image', osp.join(root, f'{split_dir}-image_2*', f'{fid}.jpg|png'))
        w, h = image_size(osp.join(root, image_rel))
        p2 = _read_p2(osp.join(base, 'calib', f'{fid}.txt'))
        plane, flipped = _read_denorm(osp.join(base, 'denorm', f'{fid}.txt'))
        res.plane_flipped = flipped
        lines = _read_lines(label_path, 'label')
    except SkipFrame as s:
        res.frame_skip = (s.reason, s.file, s.detail)
        return res

    cam2img = pad_cam2img(p2)
    instances, boxes, boxes2d, names = [], [], [], []
    for j, ln in enumerate(lines):
        where = f'{label_path}:{j + 1}'
        parts = ln.split()
        if len(parts) not in (15, 16):
            res.obj_skips.append(('malformed_line', label_path, f'{where}: {len(parts)} fields'))
            continue
        fine = parts[0].lower()
        try:
            vals = np.array([float(v) for v in parts[1:15]])
        except ValueError as err:
            res.obj_skips.append(('malformed_line', label_path, f'{where}: {err}'))
            continue
        trunc, occ = vals[0], vals[1]
        box2d = vals[3:7]
        hh, ww, ll = vals[7:10]
        loc = vals[10:13]
        ry = vals[13]
        score = float(parts[15]) if len(parts) == 16 and _is_float(parts[15]) else 0.0
        cls = FINE_TO_CLASS.get(fine)
        if cls is None:
            res.ignored[fine] += 1
            continue
        if np.all(vals[7:13] == 0):
            res.obj_skips.append(('invalid_all_zero', label_path, where))
            continue
        box = np.array([loc[0], loc[1], loc[2], ll, hh, ww, ry])
        reason = check_box(box) or check_box2d(box2d, (w, h))
        if reason is None and not np.isfinite(trunc + occ):
            reason = 'nan'
        if reason is not None:
            res.obj_skips.append((reason, label_path, where))
            continue
        trunc = float(np.clip(trunc, 0.0, 1.0))
        occ = int(np.clip(round(occ), 0, 3))
        instances.append(build_instance(box, box2d, CLASSES.index(cls), fine, trunc, occ,
                                        cam2img, h, difficulty_truncation=trunc, score=score))
        boxes.append(instances[-1]['bbox_3d'])
        boxes2d.append(box2d)
        names.append(cls)

    return finish_frame(res, instances, boxes, boxes2d, names, cam2img, (w, h), plane, sample_idx,
                        osp.relpath(osp.join(root, image_rel), out), np.eye(4))


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def image_index(root: str, split_dir: str) -> Dict[str, str]:
    """``{frame_id: image path relative to root}`` over ``{split_dir}-image_2*`` folders.

    Folders are scanned in sorted order (``-image_2`` before ``-image_2a`` ...); within a
    folder ``.jpg`` wins over ``.png``; the first hit wins (deterministic).
    """
    pat = re.compile(rf'^{re.escape(split_dir)}-image_2[a-z]?$')
    folders = sorted(d for d in os.listdir(root) if pat.match(d) and osp.isdir(osp.join(root, d)))
    index: Dict[str, str] = {}
    for d in folders:
        names = sorted(os.listdir(osp.join(root, d)),
                       key=lambda n: (osp.splitext(n)[0], IMAGE_EXTS.index(osp.splitext(n)[1].lower())
                                      if osp.splitext(n)[1].lower() in IMAGE_EXTS else 99))
        for n in names:
            stem, ext = osp.splitext(n)
            if ext.lower() in IMAGE_EXTS and stem not in index:
                index[stem] = f'{d}/{n}'
    return index


def convert_rope3d(root: str, out: Optional[str] = None, workers: int = 4,
                   splits: Optional[Sequence[str]] = None, log=print) -> Summary:
    """Convert a Rope3D root to ``{out}/rope3d_infos_{train,val}.pkl`` (see module doc).

    ``out`` defaults to ``root``; ``img_path`` in the info files is relative to ``out``.
    """
    if not osp.isdir(root):
        raise ConversionError(f'--root {root} is not a directory')
    splits = list(splits or SPLITS)
    bad = [s for s in splits if s not in SPLITS]
    if bad:
        raise ConversionError(f'unknown Rope3D split(s) {bad}; expected {list(SPLITS)}')
    present = [s for s in splits if osp.isdir(osp.join(root, SPLITS[s][0]))]
    if not present:
        raise ConversionError(
            f'--root {root} does not look like a Rope3D folder: none of '
            f'{[SPLITS[s][0] + "/" for s in splits]} exists')
    out = out or root
    summary = Summary('Rope3D', CLASSES, 'denorm files')
    tasks, listed = [], {}
    for split in splits:
        split_dir, list_name = SPLITS[split]
        list_path = osp.join(root, split_dir, list_name)
        if split not in present or not osp.isfile(list_path):
            summary.notes.append(f'{split}: {list_path} missing, split not converted')
            log(f'[create_data] warning: {list_path} missing, split {split} not converted')
            continue
        with open(list_path) as f:
            ids = [ln.strip() for ln in f if ln.strip()]
        ids = [osp.splitext(i)[0] for i in ids]
        listed[split] = len(ids)
        imgs = image_index(root, split_dir)
        for k, fid in enumerate(ids):
            tasks.append((root, out, split, split_dir, fid, imgs.get(fid), k))
    if not tasks:
        raise ConversionError(f'no frames listed under {root} for splits {splits}')
    t0 = time.time()
    results = run_frames(convert_frame, tasks, workers, desc='Rope3D')
    # (every Rope3D frame is labelled: FrameResult.labelled stays True)
    return finish_conversion(results, summary, t0, out, DATASET, listed, CLASSES, 'Rope3D', 'v1',
                             dict(ground='denorm'), log)

"""Write synthetic roadside datasets in the raw DAIR-V2X-I or Rope3D layouts.

The written files follow the real layouts exactly (see ``tools/create_data.py``), so
the converters, datasets and training run unchanged.  One extra file,
``synthetic_gt.json`` at the root, records the generator's ground truth (sites with
their true extrinsics and ground height fields, and per labelled object the rendered
2D boxes, visibility, truncation and local ground height) for tests and inspection;
the converters never read it.
"""
from __future__ import annotations

import json
import math
import os
import os.path as osp
import time
from multiprocessing import get_context
from typing import Dict, List, Optional

import cv2
import numpy as np

from ..geometry import lidar_boxes_to_camera, observation_angle
from .render import render_background, render_frame
from .scene import FULL_HEIGHT, FULL_WIDTH, SceneObject, Site, make_site, sample_objects

FORMATS = ('dair-v2x-i', 'rope3d')
MIN_VISIBLE_PX = 10
MIN_VISIBLE_FRACTION = 0.15
MIN_BOX_HEIGHT = 4.0
MIN_OBJECTS, MAX_OBJECTS = 3, 30

_SITE_CACHE: Dict[tuple, tuple] = {}


def _site(seed: int, index: int, width: int, height: int, fmt: str):
    key = (seed, index, width, height, fmt)
    if key not in _SITE_CACHE:
        site = make_site(seed, index, width, height,
                         non_orthonormal=(fmt == 'dair-v2x-i' and index == 1))
        _SITE_CACHE[key] = (site, render_background(site))
    return _SITE_CACHE[key]


def written_size(scale: float):
    """Written image size ``(W, H)`` for ``scale`` (1.0 = 1920x1080)."""
    if not (0.05 <= scale <= 1.0):
        raise ValueError(f'--scale must be in [0.05, 1], got {scale}')
    return int(round(FULL_WIDTH * scale)), int(round(FULL_HEIGHT * scale))


def _is_labelled(rec: dict) -> bool:
    box = rec['box2d']
    return (box is not None and rec['visible_px'] >= MIN_VISIBLE_PX
            and rec['visible_fraction'] >= MIN_VISIBLE_FRACTION
            and box[3] - box[1] >= MIN_BOX_HEIGHT and box[2] - box[0] >= 2.0)


def _occlusion_state(vis_frac: float) -> int:
    occ = 1.0 - vis_frac
    return 0 if occ < 0.05 else (1 if occ < 0.5 else 2)


def generate_frame(seed: int, index: int, n_sites: int, width: int, height: int,
                   fmt: str):
    """Render frame ``index``: returns ``(site, image RGB, labelled objects)``.

    Each labelled object is a dict with the generator's truth (see module doc).
    """
    site, bg = _site(seed, index % n_sites, width, height, fmt)
    rng = np.random.default_rng([seed, 1, index])
    target = int(rng.integers(MIN_OBJECTS, MAX_OBJECTS + 1))
    objects: List[SceneObject] = sample_objects(rng, site, target)
    for _ in range(4):
        image, records = render_frame(site, bg, objects, rng)
        keep = [k for k, r in enumerate(records) if _is_labelled(r)]
        if len(keep) >= MIN_OBJECTS:
            break
        objects = sample_objects(rng, site, MIN_OBJECTS - len(keep) + 2, existing=objects)
    labelled = []
    for k in keep:
        obj, rec = objects[k], records[k]
        box = lidar_boxes_to_camera(obj.gravity_center[None], obj.size[None],
                                    np.array([obj.yaw]), site.R, site.t)[0]
        alpha = float(observation_angle(box[6], box[0], box[2]))
        if rec['truncation'] <= 0.005:
            trunc_state = 0
        else:
            trunc_state = 1 if rec['trunc_axis'] == 'x' else 2
        labelled.append(dict(
            fine_type=obj.spec.name, dair_type=obj.spec.dair_type,
            rope3d_type=obj.spec.rope3d_type,
            center_world=obj.gravity_center.tolist(), size_lwh=obj.size.tolist(),
            yaw_world=float(obj.yaw), ground_z=float(obj.bottom_z),
            camera_box=box.tolist(), alpha=alpha, box2d=rec['box2d'],
            visible_box2d=rec['visible_box2d'], visible_fraction=rec['visible_fraction'],
            truncation=rec['truncation'], occluded_state=_occlusion_state(rec['visible_fraction']),
            truncated_state=trunc_state, depth=rec['depth']))
    return site, image, labelled, len(objects) - len(keep)


# ---------------------------------------------------------------------------------------
# writers
# ---------------------------------------------------------------------------------------
def _write_image(path: str, rgb: np.ndarray) -> None:
    os.makedirs(osp.dirname(path), exist_ok=True)
    if not cv2.imwrite(path, np.ascontiguousarray(rgb[..., ::-1]),
                       [cv2.IMWRITE_JPEG_QUALITY, 92]):
        raise OSError(f'could not write image {path}')


def _write_json(path: str, obj) -> None:
    os.makedirs(osp.dirname(path), exist_ok=True)
    with open(path, 'w') as f:
        json.dump(obj, f)


def _write_text(path: str, text: str) -> None:
    os.makedirs(osp.dirname(path), exist_ok=True)
    with open(path, 'w') as f:
        f.write(text)


def _dair_label(objs: List[dict]) -> List[dict]:
    out = []
    for o in objs:
        (l, w, h), c = o['size_lwh'], o['center_world']
        x1, y1, x2, y2 = o['box2d']
        out.append({
            'type': o['dair_type'],
            'truncated_state': o['truncated_state'],
            'occluded_state': o['occluded_state'],
            'alpha': round(o['alpha'], 6),
            # real DAIR-V2X files store many numbers as strings
            '2d_box': {'xmin': f'{x1:.6f}', 'ymin': f'{y1:.6f}', 'xmax': f'{x2:.6f}',
                       'ymax': f'{y2:.6f}'},
            '3d_dimensions': {'h': f'{h:.6f}', 'w': f'{w:.6f}', 'l': f'{l:.6f}'},
            '3d_location': {'x': round(c[0], 6), 'y': round(c[1], 6), 'z': round(c[2], 6)},
            'rotation': round(o['yaw_world'], 6),
        })
    return out


def _write_dair_frame(root: str, fid: str, site: Site, image, objs, labelled: bool):
    _write_image(osp.join(root, 'image', f'{fid}.jpg'), image)
    k = site.K
    _write_json(osp.join(root, 'calib', 'camera_intrinsic', f'{fid}.json'),
                {'cam_D': [0.0, 0.0, 0.0, 0.0, 0.0], 'cam_K': [round(v, 6) for v in k.ravel()]})
    _write_json(osp.join(root, 'calib', 'virtuallidar_to_camera', f'{fid}.json'),
                {'rotation': np.round(site.R_written, 9).tolist(),
                 'translation': [[round(float(v), 9)] for v in site.t]})
    if labelled:
        _write_json(osp.join(root, 'label', 'camera', f'{fid}.json'), _dair_label(objs))


def _rope3d_lines(objs: List[dict], rng: np.random.Generator) -> List[str]:
    lines = []
    for o in objs:
        x, y, z, l, h, w, ry = o['camera_box']
        alpha = o['alpha']
        # real Rope3D labels carry angles outside [-pi, pi]
        if rng.uniform() < 0.05:
            ry += 2 * math.pi * rng.choice([-1.0, 1.0])
        if rng.uniform() < 0.05:
            alpha += 2 * math.pi * rng.choice([-1.0, 1.0])
        x1, y1, x2, y2 = o['box2d']
        lines.append(f"{o['rope3d_type']} {o['truncation']:.4f} {o['occluded_state']} "
                     f'{alpha:.6f} {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} {h:.6f} {w:.6f} '
                     f'{l:.6f} {x:.6f} {y:.6f} {z:.6f} {ry:.6f}')
    if objs and rng.uniform() < 0.1:
        # invalid object as found in real Rope3D labels: all-zero location and size
        lines.append('car 0 0 0.000000 10.00 10.00 20.00 20.00 0 0 0 0 0 0 0')
    return lines


def _write_rope3d_frame(root: str, fid: str, split_dir: str, image_dir: str, site: Site,
                        image, objs, rng):
    _write_image(osp.join(root, image_dir, f'{fid}.jpg'), image)
    p2 = np.concatenate([site.K, np.zeros((3, 1))], axis=1)
    _write_text(osp.join(root, split_dir, 'calib', f'{fid}.txt'),
                'P2: ' + ' '.join(f'{v:.6f}' for v in p2.ravel()) + '\n')
    _write_text(osp.join(root, split_dir, 'denorm', f'{fid}.txt'),
                ' '.join(f'{v:.10f}' for v in site.plane) + '\n')
    _write_text(osp.join(root, split_dir, 'label_2', f'{fid}.txt'),
                '\n'.join(_rope3d_lines(objs, rng)) + ('\n' if objs else ''))


def _frame_job(args):
    (fmt, root, seed, index, n_sites, width, height, fid, split) = args
    site, image, objs, n_unlabelled = generate_frame(seed, index, n_sites, width, height, fmt)
    if fmt == 'dair-v2x-i':
        _write_dair_frame(root, fid, site, image, objs, labelled=(split != 'test'))
    else:
        split_dir = 'training' if split == 'train' else 'validation'
        rng = np.random.default_rng([seed, 2, index])
        _write_rope3d_frame(root, fid, split_dir, f'{split_dir}-image_2', site, image, objs, rng)
    return dict(frame_id=fid, split=split, site=site.index, objects=objs,
                unlabelled_objects=n_unlabelled)


def rope3d_frame_id(site: int, index: int) -> str:
    """Rope3D-like frame id string (real ids are long strings, not integers)."""
    return f'{1630 + site:04d}_synth{site:02d}_{index:06d}_obstacle'


def make_synthetic(fmt: str, out: str, frames: int, seed: int = 0, scale: float = 0.25,
                   val_frames: Optional[int] = None, test_frames: int = 0, sites: int = 4,
                   workers: int = 1, verbose: bool = True, extra_train_frames: int = 0) -> dict:
    """Generate a synthetic dataset in the raw layout ``fmt`` under ``out``.

    Args:
        fmt: ``'dair-v2x-i'`` or ``'rope3d'``.
        frames: number of training frames.
        val_frames: validation frames (default ``max(1, frames // 4)``).
        test_frames: DAIR-V2X-I only: unlabelled test frames (like the real test split).
        extra_train_frames: further training frames, drawn after the validation and test
            frames (frame indices ``frames + val_frames + test_frames`` on): the
            validation and test frames stay those of the same ``frames``, ``val_frames``
            and ``seed`` without them, so that runs with more training data are
            measured on the same held-out frames.
        sites: number of intersections (camera installations); frame i uses site
            ``i % sites``.
        scale: written resolution relative to 1920x1080 (intrinsics scaled with it).

    Returns:
        The ground-truth record written to ``out/synthetic_gt.json`` (plus timing).
    """
    if fmt not in FORMATS:
        raise ValueError(f'unknown format {fmt!r}; expected one of {FORMATS}')
    if frames < 1:
        raise ValueError('--frames must be >= 1')
    if sites < 1:
        raise ValueError('--sites must be >= 1')
    if extra_train_frames < 0:
        raise ValueError('--extra-train-frames must be >= 0')
    if test_frames and fmt != 'dair-v2x-i':
        raise ValueError('--test-frames is only meaningful for dair-v2x-i (Rope3D has no test split)')
    width, height = written_size(scale)
    val_frames = max(1, frames // 4) if val_frames is None else int(val_frames)
    splits = (['train'] * frames + ['val'] * val_frames + ['test'] * int(test_frames) +
              ['train'] * int(extra_train_frames))
    jobs = []
    for i, split in enumerate(splits):
        fid = f'{i:06d}' if fmt == 'dair-v2x-i' else rope3d_frame_id(i % sites, i)
        jobs.append((fmt, out, seed, i, sites, width, height, fid, split))
    os.makedirs(out, exist_ok=True)
    t0 = time.time()
    if workers > 1:
        # spawn: the workers use OpenCV, whose thread pool is not fork-safe
        with get_context('spawn').Pool(workers) as pool:
            results = pool.map(_frame_job, jobs, chunksize=max(1, len(jobs) // (4 * workers)))
    else:
        results = [_frame_job(j) for j in jobs]
    elapsed = time.time() - t0

    site_objs = [_site(seed, k, width, height, fmt)[0] for k in range(min(sites, len(jobs)))]
    if fmt == 'dair-v2x-i':
        data_info = []
        for r in results:
            fid = r['frame_id']
            entry = {
                'image_path': f'image/{fid}.jpg',
                'calib_camera_intrinsic_path': f'calib/camera_intrinsic/{fid}.json',
                'calib_virtuallidar_to_camera_path': f'calib/virtuallidar_to_camera/{fid}.json',
                'batch_id': f"{r['site']:03d}", 'intersection_loc': f"synthetic_{r['site']:02d}",
                'image_timestamp': str(1600000000000000 + int(fid) * 100000),
            }
            if r['split'] != 'test':
                entry['label_camera_std_path'] = f'label/camera/{fid}.json'
            data_info.append(entry)
        _write_json(osp.join(out, 'data_info.json'), data_info)
        split = {s: [r['frame_id'] for r in results if r['split'] == s]
                 for s in ('train', 'val', 'test')}
        # official file name, plus a short alias
        _write_json(osp.join(out, 'single-infrastructure-split-data.json'), split)
        _write_json(osp.join(out, 'split.json'), split)
    else:
        for split_dir, list_name, s in (('training', 'train.txt', 'train'),
                                        ('validation', 'val.txt', 'val')):
            ids = [r['frame_id'] for r in results if r['split'] == s]
            _write_text(osp.join(out, split_dir, list_name), ''.join(f'{i}\n' for i in ids))

    gt = dict(format=fmt, seed=seed, scale=scale, image_size=[width, height],
              sites=[s.to_json() for s in site_objs],
              frames={r['frame_id']: dict(split=r['split'], site=r['site'],
                                          objects=r['objects'],
                                          unlabelled_objects=r['unlabelled_objects'])
                      for r in results})
    _write_json(osp.join(out, 'synthetic_gt.json'), gt)
    n_obj = sum(len(r['objects']) for r in results)
    if verbose:
        print(f'[make_synthetic] {fmt}: {len(results)} frames ({frames + extra_train_frames} '
              f'train, {val_frames} val, '
              f'{test_frames} test), {n_obj} labelled objects, {width}x{height}, '
              f'{elapsed:.1f} s -> {out}')
    gt['elapsed_s'] = elapsed
    return gt

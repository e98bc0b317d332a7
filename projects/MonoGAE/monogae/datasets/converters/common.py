"""Shared machinery of the DAIR-V2X-I and Rope3D info converters.

A converter maps every frame (in parallel, in a deterministic order) to a
:class:`FrameResult`: the mmdet3d 1.x info entry or the reason it was skipped, the
objects it skipped (reason + file), and the numbers the summary reports (2D/3D box
consistency, ground residuals, extrinsic orthonormality).  :class:`Summary` aggregates
them and prints the table; :func:`write_info_file` writes ``{dataset}_infos_{split}.pkl``.

Info entry (one per image)::

    sample_idx   int            frame_id  str (the dataset's id, e.g. '000123')
    images.CAM2  img_path (relative to the folder of the info file), height, width,
                 cam2img 4x4 list, lidar2cam 4x4 list
    denorm       [a, b, c, d]   ground plane, unit normal, b < 0, d = camera height
    instances    list of dicts: bbox [x1, y1, x2, y2], bbox_label, bbox_3d
                 [x, y, z (bottom centre), l, h, w, ry], bbox_label_3d, depth,
                 center_2d (projection of the gravity centre), truncated, occluded,
                 alpha, score, difficulty, fine_type
"""
from __future__ import annotations

import json
import os
import os.path as osp
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ...ground.camera_prior import camera_ground_points, save_camera_ground_points
from ..geometry import (box_iou_2d, gravity_centers, kitti_difficulty, observation_angle,
                        point_plane_height, project_points, projected_boxes_2d, wrap_angle)

INFO_VERSION = '1.1'
MIN_DEPTH = 0.5  # gravity centres closer than this along camera z: "behind the camera"


class ConversionError(RuntimeError):
    """A fatal converter error (e.g. a wrong ``--root``): one clear message."""


class SkipFrame(Exception):
    """Raised inside a frame worker: the frame is skipped for ``reason``."""

    def __init__(self, reason: str, file: str, detail: str = ''):
        super().__init__(f'{reason}: {file} {detail}'.strip())
        self.reason, self.file, self.detail = reason, file, detail


@dataclass
class FrameResult:
    split: str
    frame_id: str
    info: Optional[dict] = None
    frame_skip: Optional[Tuple[str, str, str]] = None  # (reason, file, detail)
    obj_skips: List[Tuple[str, str, str]] = field(default_factory=list)
    ignored: Counter = field(default_factory=Counter)  # fine types outside the classes
    ious: List[Tuple[str, float, float]] = field(default_factory=list)  # (cls, plain, aligned)
    bottoms: Optional[np.ndarray] = None  # (N, 3) bottom centres of kept instances
    rotation_dev: Optional[float] = None  # ||M - R||_F of the extrinsic rotation
    rotation_det: Optional[float] = None
    extrinsic_key: Optional[str] = None
    plane_flipped: bool = False
    labelled: bool = True


def as_float(value, what: str) -> float:
    """Parse a number that may be a JSON string; raise ValueError naming ``what``."""
    if isinstance(value, bool):
        raise ValueError(f'{what}: expected a number, got {value!r}')
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{what}: expected a number, got {value!r}') from None


def load_json(path: str, what: str):
    """Load a JSON file; missing -> SkipFrame('missing_<what>'), malformed -> 'malformed_json'."""
    if not osp.isfile(path):
        raise SkipFrame(f'missing_{what}', path)
    try:
        with open(path) as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise SkipFrame('malformed_json', path, str(err)) from None


def image_size(path: str) -> Tuple[int, int]:
    """``(width, height)`` read from the image header (no full decode)."""
    from PIL import Image, UnidentifiedImageError
    if not osp.isfile(path):
        raise SkipFrame('missing_image', path)
    try:
        with Image.open(path) as im:
            w, h = im.size
    except (UnidentifiedImageError, OSError) as err:
        raise SkipFrame('corrupt_image', path, str(err)) from None
    if w <= 0 or h <= 0:
        raise SkipFrame('corrupt_image', path, f'size {w}x{h}')
    return int(w), int(h)


def check_box(box7: np.ndarray) -> Optional[str]:
    """Reason a camera box ``(7,)`` is unusable, or None."""
    if not np.all(np.isfinite(box7)):
        return 'nan'
    if np.any(box7[3:6] <= 0):
        return 'non_positive_size'
    if box7[2] <= MIN_DEPTH:
        return 'behind_camera'
    return None


def check_box2d(box2d: np.ndarray, img_wh) -> Optional[str]:
    if not np.all(np.isfinite(box2d)):
        return 'nan'
    if box2d[2] <= box2d[0] or box2d[3] <= box2d[1]:
        return 'invalid_2d_box'
    return None


def build_instance(box7: np.ndarray, box2d: np.ndarray, label: int, fine_type: str,
                   truncated: float, occluded: int, cam2img: np.ndarray, img_h: int,
                   difficulty_truncation: float, score: float = 0.0) -> dict:
    """One info instance (see module doc).  ``alpha`` follows the conventions
    (``ry - atan2(x, z)``); ``difficulty_truncation`` is the truncation fraction used for
    the KITTI-style difficulty."""
    box7 = box7.astype(np.float64).copy()
    box7[6] = float(wrap_angle(box7[6]))
    g = gravity_centers(box7[None])[0]
    uv, depth = project_points(g[None], cam2img)
    height = float(box2d[3] - box2d[1])
    diff = kitti_difficulty([height], [occluded], [difficulty_truncation], img_height=img_h)
    return dict(
        bbox=[float(v) for v in box2d],
        bbox_label=int(label),
        bbox_3d=[float(v) for v in box7],
        bbox_label_3d=int(label),
        depth=float(depth[0]),
        center_2d=[float(uv[0, 0]), float(uv[0, 1])],
        truncated=float(truncated),
        occluded=int(occluded),
        alpha=float(observation_angle(box7[6], box7[0], box7[2])),
        score=float(score),
        difficulty=int(diff[0]),
        fine_type=str(fine_type),
    )


def consistency_ious(boxes: np.ndarray, boxes_2d: np.ndarray, cam2img, img_wh,
                     plane) -> Tuple[np.ndarray, np.ndarray]:
    """IoU of annotated 2D boxes with projected 3D boxes: yaw-only and ground-aligned."""
    if len(boxes) == 0:
        return np.zeros(0), np.zeros(0)
    plain, _ = projected_boxes_2d(boxes, cam2img, img_wh)
    aligned, _ = projected_boxes_2d(boxes, cam2img, img_wh, plane=plane)
    return box_iou_2d(plain, boxes_2d), box_iou_2d(aligned, boxes_2d)


def matrix4(m) -> List[List[float]]:
    return [[float(v) for v in row] for row in np.asarray(m, dtype=np.float64)]


def finish_frame(res: FrameResult, instances: List[dict], boxes: Sequence, boxes_2d: Sequence,
                 names: Sequence[str], cam2img, img_wh, plane, sample_idx, img_path: str,
                 lidar2cam) -> FrameResult:
    """Complete ``res`` for a converted frame: the 2D/3D consistency IoUs and the bottom
    centres of the kept objects (camera boxes ``boxes``, annotated 2D boxes ``boxes_2d``,
    classes ``names``) and the info entry (see the module doc); ``img_path`` is relative to
    the info file's folder."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    plain, aligned = consistency_ious(boxes, np.asarray(boxes_2d).reshape(-1, 4), cam2img, img_wh,
                                      plane)
    res.ious = list(zip(names, plain.tolist(), aligned.tolist()))
    res.bottoms = boxes[:, :3].copy()
    w, h = img_wh
    res.info = dict(
        sample_idx=sample_idx,
        frame_id=res.frame_id,
        images=dict(CAM2=dict(img_path=img_path, height=h, width=w, cam2img=matrix4(cam2img),
                              lidar2cam=matrix4(lidar2cam))),
        denorm=[float(v) for v in plane],
        instances=instances,
    )
    return res


def run_frames(fn: Callable, tasks: Sequence, workers: int, desc: str) -> List[FrameResult]:
    """Run ``fn`` over ``tasks`` (in order) with a process pool and a progress bar."""
    from tqdm import tqdm
    if workers <= 1 or len(tasks) < 2:
        return [fn(t) for t in tqdm(tasks, desc=desc, unit='frame', mininterval=0.5)]
    chunk = max(1, min(64, len(tasks) // (8 * workers)))
    with get_context('fork').Pool(workers, initializer=_worker_init) as pool:
        return list(tqdm(pool.imap(fn, tasks, chunksize=chunk), total=len(tasks), desc=desc,
                         unit='frame', mininterval=0.5))


def _worker_init():
    # frame workers only use numpy / PIL / json; never touch OpenCV or torch thread pools
    # in a forked child (they may deadlock on locks held by the parent's threads)
    os.environ['OMP_NUM_THREADS'] = '1'


def write_info_file(path: str, data_list: List[dict], classes: Sequence[str], dataset: str,
                    version: str, split: str, extra_meta: Optional[dict] = None) -> None:
    """Write an mmdet3d 1.x info pickle (``metainfo`` + ``data_list``)."""
    import mmengine
    meta = dict(classes=list(classes), categories={c: i for i, c in enumerate(classes)},
                dataset=dataset, version=version, info_version=INFO_VERSION, split=split)
    if extra_meta:
        meta.update(extra_meta)
    os.makedirs(osp.dirname(osp.abspath(path)), exist_ok=True)
    # canonical objects (a JSON round trip, exact for floats): the pickle's bytes then
    # depend only on the content, not on which process built which frame
    obj = json.loads(json.dumps(dict(metainfo=meta, data_list=data_list), allow_nan=False))
    mmengine.dump(obj, path, file_format='pkl')


def _pct(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float('nan')


class Summary:
    """Aggregates :class:`FrameResult` s and prints/writes the conversion summary."""

    def __init__(self, dataset: str, classes: Sequence[str], ground: str):
        self.dataset, self.classes, self.ground = dataset, list(classes), ground
        self.splits: Dict[str, dict] = {}
        self.frame_skips: Dict[str, List[Tuple[str, str]]] = defaultdict(list)
        self.obj_skips: Dict[str, List[Tuple[str, str]]] = defaultdict(list)
        self.ignored: Counter = Counter()
        self.fine: Counter = Counter()
        self.ious: Dict[str, List[Tuple[float, float]]] = defaultdict(list)
        self.residuals: List[float] = []
        self.rot_devs: List[float] = []
        self.rot_dets: List[float] = []
        self.plane_flips = 0
        self.notes: List[str] = []
        self.elapsed = 0.0
        self.n_frames_total = 0

    def add_split(self, split: str, results: Iterable[FrameResult], n_listed: int) -> None:
        s = dict(listed=n_listed, converted=0, skipped=0, without_labels=0,
                 objects=Counter(), unlabelled=0)
        for r in results:
            self.n_frames_total += 1
            if r.frame_skip is not None:
                s['skipped'] += 1
                reason, file, detail = r.frame_skip
                self.frame_skips[reason].append((file, detail))
                continue
            s['converted'] += 1
            s['unlabelled'] += int(not r.labelled)
            if not r.info['instances']:
                s['without_labels'] += 1
            for inst in r.info['instances']:
                s['objects'][self.classes[inst['bbox_label_3d']]] += 1
                self.fine[inst['fine_type']] += 1
            for reason, file, detail in r.obj_skips:
                self.obj_skips[reason].append((file, detail))
            self.ignored.update(r.ignored)
            for cls, a, b in r.ious:
                self.ious[cls].append((a, b))
            if r.rotation_dev is not None:
                self.rot_devs.append(r.rotation_dev)
                self.rot_dets.append(r.rotation_det)
            self.plane_flips += int(r.plane_flipped)
        self.splits[split] = s

    # ------------------------------------------------------------------ reporting
    def as_dict(self) -> dict:
        res = np.asarray(self.residuals, dtype=np.float64)
        d = dict(
            dataset=self.dataset, ground=self.ground, elapsed_s=round(self.elapsed, 3),
            frames_per_s=round(self.n_frames_total / self.elapsed, 2) if self.elapsed else None,
            splits={k: dict(v, objects=dict(v['objects'])) for k, v in self.splits.items()},
            skipped_frames={k: dict(count=len(v), examples=[f for f, _ in v[:5]])
                            for k, v in sorted(self.frame_skips.items())},
            skipped_objects={k: dict(count=len(v), examples=[f for f, _ in v[:5]])
                             for k, v in sorted(self.obj_skips.items())},
            ignored_types=dict(sorted(self.ignored.items())),
            fine_types=dict(sorted(self.fine.items())),
            consistency_iou={c: dict(n=len(v), median_plain=_pct([a for a, _ in v], 50),
                                     p10_plain=_pct([a for a, _ in v], 10),
                                     median_ground_aligned=_pct([b for _, b in v], 50),
                                     p10_ground_aligned=_pct([b for _, b in v], 10))
                             for c, v in sorted(self.ious.items())},
            ground_residuals=dict(n=int(res.size), median_abs=_pct(np.abs(res), 50),
                                  p90_abs=_pct(np.abs(res), 90),
                                  max_abs=float(np.abs(res).max()) if res.size else float('nan'),
                                  mean=float(res.mean()) if res.size else float('nan')),
            planes_flipped_to_b_negative=self.plane_flips,
            notes=self.notes,
        )
        if self.rot_devs:
            d['extrinsic_rotation'] = dict(
                worst_frobenius_deviation=float(np.max(self.rot_devs)),
                det_min=float(np.min(self.rot_dets)), det_max=float(np.max(self.rot_dets)),
                non_orthonormal_frames=int(np.sum(np.asarray(self.rot_devs) > 1e-3)))
        return d

    def format(self) -> str:
        from terminaltables import AsciiTable
        d = self.as_dict()
        out = []
        rows = [['split', 'listed', 'converted', 'skipped', 'no labels'] + self.classes]
        for k, v in self.splits.items():
            nl = ('n/a (unlabelled split)' if v['converted'] and v['unlabelled'] == v['converted']
                  else v['without_labels'])
            rows.append([k, v['listed'], v['converted'], v['skipped'], nl]
                        + [v['objects'].get(c, 0) for c in self.classes])
        out.append(AsciiTable(rows, f' {self.dataset}: frames and objects ').table)
        rows = [['skipped', 'reason', 'count', 'files (first 3)']]
        for kind, table in (('frame', self.frame_skips), ('object', self.obj_skips)):
            for reason, v in sorted(table.items()):
                files = sorted({f for f, _ in v})[:3]
                rows.append([kind, reason, len(v), '\n'.join(files)])
        for t, n in sorted(self.ignored.items()):
            rows.append(['object', f'ignored class {t}', n, ''])
        if len(rows) == 1:
            rows.append(['-', 'nothing skipped', 0, ''])
        out.append(AsciiTable(rows, ' skipped ').table)
        rows = [['class', 'n', 'IoU med (plain)', 'IoU p10 (plain)', 'IoU med (ground)',
                 'IoU p10 (ground)']]
        for c, v in d['consistency_iou'].items():
            rows.append([c, v['n'], f"{v['median_plain']:.3f}", f"{v['p10_plain']:.3f}",
                         f"{v['median_ground_aligned']:.3f}", f"{v['p10_ground_aligned']:.3f}"])
        out.append(AsciiTable(rows, ' 2D box vs projected 3D box ').table)
        g = d['ground_residuals']
        rows = [['quantity', 'value'],
                ['ground plane', self.ground],
                ['bottom-centre residual |r| median / p90 / max (m)',
                 f"{g['median_abs']:.3f} / {g['p90_abs']:.3f} / {g['max_abs']:.3f}"],
                ['bottom-centre residual mean (m)', f"{g['mean']:.3f}"],
                ['planes flipped to b < 0', self.plane_flips]]
        if 'extrinsic_rotation' in d:
            e = d['extrinsic_rotation']
            rows += [['extrinsic worst ||M - R||_F', f"{e['worst_frobenius_deviation']:.4f}"],
                     ['extrinsic det min / max', f"{e['det_min']:.4f} / {e['det_max']:.4f}"],
                     ['non-orthonormal frames (dev > 1e-3)', e['non_orthonormal_frames']]]
        rows.append(['frames / s', f"{d['frames_per_s']}"])
        out.append(AsciiTable(rows, ' checks ').table)
        for n in self.notes:
            out.append(f'note: {n}')
        return '\n'.join(out)

    def write(self, path: str) -> None:
        with open(path, 'w') as f:
            json.dump(self.as_dict(), f, indent=1, sort_keys=False, default=float)


def write_camera_ground_points(data_list: Sequence[dict], path: str, source: str = '',
                               bev_cell: float = 1.0, log=print) -> None:
    """Per fixed camera, the ground points of the frames ``data_list`` (a training
    split; :func:`monogae.ground.camera_prior.camera_ground_points`), written to
    ``path``."""
    table = camera_ground_points(data_list, bev_cell=bev_cell)
    save_camera_ground_points(path, table, meta=dict(source=source, bev_cell=bev_cell,
                                                     frames=len(data_list)))
    n_pts = sum(len(v['points']) for v in table.values())
    log(f'[create_data] wrote {path} ({len(table)} cameras, {n_pts} ground points)')


def finish_conversion(results: List[FrameResult], summary: Summary, t0: float, out: str,
                      file_prefix: str, listed: Mapping[str, int], classes: Sequence[str],
                      dataset: str, version: str, extra_meta: Optional[dict],
                      log=print) -> Summary:
    """The end of a conversion, shared by the converters: the ground residuals of the
    labelled frames, the elapsed time (since ``t0``), one ``{file_prefix}_infos_{split}.pkl``
    and one summary row per split of ``listed`` (split -> number of listed frames, in
    order), ``{file_prefix}_camera_ground_points.pkl`` from the training split (the
    cameras' ground points, :mod:`monogae.ground.camera_prior`), then
    ``{file_prefix}_convert_summary.json`` and the printed table."""
    for r in results:
        if r.info is not None and r.labelled and len(r.bottoms):
            summary.residuals.extend(point_plane_height(r.bottoms, r.info['denorm']).tolist())
    summary.elapsed = time.time() - t0
    by_split = defaultdict(list)
    for r in results:
        by_split[r.split].append(r)
    for split, n_listed in listed.items():
        summary.add_split(split, by_split[split], n_listed)
        data_list = [r.info for r in by_split[split] if r.info is not None]
        path = osp.join(out, f'{file_prefix}_infos_{split}.pkl')
        write_info_file(path, data_list, classes, dataset, version, split, extra_meta)
        log(f'[create_data] wrote {path} ({len(data_list)} frames)')
        if split == 'train' and data_list:
            write_camera_ground_points(data_list, osp.join(
                out, f'{file_prefix}_camera_ground_points.pkl'), source=path, log=log)
    summary.write(osp.join(out, f'{file_prefix}_convert_summary.json'))
    log(summary.format())
    return summary

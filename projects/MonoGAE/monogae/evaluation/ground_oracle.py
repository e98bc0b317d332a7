"""How good can a ground-plane depth be on a dataset?  An oracle analysis of plane sources.

For every ground-truth object of the chosen classes and difficulty, the ray through its
true projected gravity centre (optionally moved by Gaussian pixel noise, the model's
centre error) meets the plane of gravity centres of one *plane source* (the plane
raised by ``-n_y h / 2`` for the true height ``h``, as :meth:`MonoGAEHead.ground_depth`
does).  The
true box moved to that point (true size and heading) is compared with the truth: the
median / p90 absolute depth error and the fraction of boxes with 3D IoU >= ``iou_thr``
(an upper bound of the AP3D that depth from that plane allows).

Plane sources:

* ``calibrated``: the frame's calibrated plane ``denorm`` (one plane per frame);
* ``refined (own)``: the frame's own refined ground-plane equation map (the ground
  module's training target, :func:`monogae.ground.refined_ground_map`, from the
  frame's annotated bottom centres), sampled bilinearly at the centre;
* ``refined (camera mean)``: the mean of the refined maps of the *training* frames
  of the same camera (same intrinsics and calibrated plane): what a plane map that
  has memorised each fixed roadside camera's ground would predict for a new frame;
* ``refined (camera median)``: their per-cell median, the optimum of the L1 loss on
  the full refined map: where a cell lies in an object triangle in fewer than half of
  the frames, it is G;
* ``refined cells (camera median)``: the per-cell median over the frames in which
  the cell *is* refined (G where it never is): the L1 optimum when only the refined
  cells are supervised (``GenerateGroundPlaneMap(refined_cells_only=True)``);
* ``predicted map (model)``: a model's predicted plane maps of the evaluated frames
  (``model_maps``, e.g. from :func:`predicted_ground_maps`).

Frames: camera frame (x right, y down, z forward), boxes ``(x, y, z, l, h, w, ry)``
with ``(x, y, z)`` the bottom centre (mmdet3d's camera boxes); pixels of the info's
image (no resize).
"""
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

from ..ground import normalize_plane, refined_ground_map
from ..ground.camera_prior import camera_key as _camera_key
from .kitti_ap import KITTI_DIFFICULTIES

__all__ = ['ground_depth_oracle', 'format_ground_oracle', 'camera_key',
           'predicted_ground_maps']

_LEVELS = {lv.name: (lv.min_height, lv.max_occlusion, lv.max_truncation)
           for lv in KITTI_DIFFICULTIES}


def camera_key(info: Mapping) -> str:
    """Key of a fixed camera of an info (:func:`monogae.ground.camera_prior.camera_key`:
    intrinsics and calibrated plane, rounded)."""
    return _camera_key(info['images']['CAM2']['cam2img'], info['denorm'])


def _frame(info: Mapping, where: str):
    img = info.get('images', {}).get('CAM2')
    if img is None or 'cam2img' not in img:
        raise KeyError(f"{where}: no images['CAM2']['cam2img']")
    if info.get('denorm') is None:
        raise KeyError(f"{where}: no 'denorm' (the oracle needs the calibrated plane)")
    cam = np.asarray(img['cam2img'], np.float64)
    plane = normalize_plane(np.asarray(info['denorm'], np.float64), field=f'{where}: denorm')
    hw = (int(img['height']), int(img['width']))
    boxes = np.asarray([i['bbox_3d'] for i in info.get('instances', [])],
                       np.float64).reshape(-1, 7)
    if not np.isfinite(boxes).all():
        raise ValueError(f'{where}: non-finite bbox_3d')
    return cam, plane, hw, boxes


def _refined(cam, plane, hw, boxes, stride, with_mask=False):
    gmap, mask, _ = refined_ground_map(cam, plane, boxes[:, :3], hw, stride=stride,
                                       mask_global=True)
    return (gmap.astype(np.float64), mask) if with_mask else gmap.astype(np.float64)


def _refined_cell_median(maps: np.ndarray, masks: np.ndarray, plane: np.ndarray
                         ) -> np.ndarray:
    """Per-cell median of ``maps`` (F, Hg, Wg, 4) over the frames where ``masks``
    (F, Hg, Wg) is True; ``plane`` (4,) where no frame is."""
    vals = np.where(masks[..., None], maps, np.nan)
    out = np.broadcast_to(plane, maps.shape[1:]).copy()
    any_ = masks.any(0)
    if any_.any():
        out[any_] = np.nanmedian(vals[:, any_], axis=0)
    return out


def _sample(gmap: np.ndarray, uv: np.ndarray, stride: int) -> np.ndarray:
    """Bilinear plane of map ``gmap`` (Hg, Wg, 4) at pixels ``uv`` (N, 2) (cell centres at
    ``(c + 0.5) stride``, clamped at the border), renormalised."""
    from scipy.ndimage import map_coordinates
    coords = [uv[:, 1] / stride - 0.5, uv[:, 0] / stride - 0.5]
    p = np.stack([map_coordinates(gmap[..., c], coords, order=1, mode='nearest')
                  for c in range(gmap.shape[-1])], 1)
    return p / np.linalg.norm(p[:, :3], axis=1, keepdims=True)


def _move_to_plane(boxes: np.ndarray, uv: np.ndarray, cam: np.ndarray,
                   planes: np.ndarray) -> np.ndarray:
    """Boxes (N, 7) moved so that their gravity centre lies on the ray of ``uv`` where
    it meets ``planes`` (N, 4) raised by half the box height; NaN where it misses."""
    ray = np.linalg.solve(cam[:3, :3], np.stack([uv[:, 0], uv[:, 1], np.ones(len(uv))]))
    ray = ray.T  # (N, 3), z = 1
    # gravity centre = bottom centre - h / 2 along the camera's y: n.g + d = -n_y h / 2
    lifted_d = planes[:, 3] + 0.5 * boxes[:, 4] * planes[:, 1]
    denom = np.einsum('ij,ij->i', planes[:, :3], ray)
    with np.errstate(divide='ignore', invalid='ignore'):
        t = -lifted_d / denom
    t[~(t > 0)] = np.nan
    out = boxes.copy()
    out[:, :3] = t[:, None] * ray
    out[:, 1] += 0.5 * boxes[:, 4]  # gravity centre -> bottom centre
    return out


def _iou3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import torch
    from mmdet3d.structures import CameraInstance3DBoxes
    if len(a) == 0:
        return np.zeros(0)
    ok = np.isfinite(b).all(1)
    res = np.zeros(len(a))
    if ok.any():
        ta = CameraInstance3DBoxes(torch.as_tensor(a[ok], dtype=torch.float32))
        tb = CameraInstance3DBoxes(torch.as_tensor(b[ok], dtype=torch.float32))
        res[ok] = CameraInstance3DBoxes.overlaps(ta, tb).diagonal().numpy()
    return res


def ground_depth_oracle(infos: Sequence[Mapping], train_infos: Optional[Sequence[Mapping]] = None,
                        classes: Sequence[str] = ('Car', ), class_names: Sequence[str] = (
                            'Car', 'Pedestrian', 'Cyclist'),
                        difficulty: str = 'moderate', noise_px: Sequence[float] = (0.0, 1.0, 2.0),
                        stride: int = 16, iou_thr: float = 0.5, seed: int = 0,
                        model_maps: Optional[Mapping] = None) -> Dict:
    """The oracle table (module docstring) over the info ``data_list`` entries ``infos``.

    Args:
        infos: frames evaluated (mmdet3d info dicts: ``images.CAM2.cam2img``, height,
            width, ``denorm``, ``instances`` with ``bbox_3d``, ``bbox``, ``center_2d``,
            ``bbox_label_3d``, ``occluded``, ``truncated``).
        train_infos: frames whose refined maps are averaged per camera (the camera-mean
            source; left out when None or when no training frame shares a camera).
        classes: evaluated classes (names in ``class_names``, the label order).
        difficulty: KITTI level of the evaluated objects (2D height, occlusion,
            truncation), or ``'all'``.
        noise_px: standard deviations (pixels, per axis) of the centre noise.
        stride: grid stride of the refined maps (the model's plane map: 16).
        iou_thr: 3D IoU of a box counted as localised.
        model_maps: ``{sample_idx: (map (Hg, Wg, 4), (sx, sy), map_stride)}``: a model's
            plane map of each evaluated frame on its network input, the input's scale
            from the info image (``scale_factor``) and the map's stride in input pixels
            (the ``predicted map (model)`` source; frames without a map are an error).

    Returns:
        dict with ``num_objects``, ``rows`` (list of dicts: source, noise_px,
        median/p90 depth error in metres, fraction at IoU >= ``iou_thr``) and
        ``skipped`` (objects whose ray missed a plane, per source).
    """
    if difficulty != 'all' and difficulty not in _LEVELS:
        raise ValueError(f"difficulty must be one of {sorted(_LEVELS)} or 'all', got "
                         f'{difficulty!r}')
    labels = {class_names.index(c) for c in classes}
    camera_maps: Dict[str, Dict[tuple, np.ndarray]] = {}
    if train_infos:
        acc: Dict[tuple, List] = {}
        for k, info in enumerate(train_infos):
            cam, plane, hw, boxes = _frame(info, f'train frame {info.get("sample_idx", k)}')
            acc.setdefault(camera_key(info), []).append(
                _refined(cam, plane, hw, boxes, stride, with_mask=True) + (plane, ))
        for key, frames in acc.items():
            maps = np.stack([f[0] for f in frames])
            masks = np.stack([f[1] for f in frames])
            camera_maps.setdefault('refined (camera mean)', {})[key] = maps.mean(0)
            camera_maps.setdefault('refined (camera median)', {})[key] = np.median(maps, 0)
            camera_maps.setdefault('refined cells (camera median)', {})[key] = \
                _refined_cell_median(maps, masks, frames[0][2])

    camera_sources = ('refined (camera mean)', 'refined (camera median)',
                      'refined cells (camera median)')
    sources = ['calibrated', 'refined (own)', *camera_sources]
    if model_maps is not None:
        sources.append('predicted map (model)')
    gt, uv, planes = [], [], {name: [] for name in sources}
    map_scale = []  # per frame: (sx, sy, stride) of the model's map
    cams = []  # one per evaluated frame
    for k, info in enumerate(infos):
        where = f'frame {info.get("sample_idx", k)}'
        cam, plane, hw, boxes = _frame(info, where)
        sel = []
        for j, ins in enumerate(info.get('instances', [])):
            if ins.get('bbox_label_3d', ins.get('bbox_label')) not in labels:
                continue
            if difficulty != 'all':
                min_h, max_occ, max_trunc = _LEVELS[difficulty]
                b = ins['bbox']
                if (b[3] - b[1] <= min_h or ins.get('occluded', 0) > max_occ or
                        ins.get('truncated', 0.0) > max_trunc):
                    continue
            if 'center_2d' not in ins:
                raise KeyError(f"{where}: instance {j} has no 'center_2d'")
            sel.append(j)
        if not sel:
            continue
        c2d = np.asarray([info['instances'][j]['center_2d'] for j in sel], np.float64)
        own = _refined(cam, plane, hw, boxes, stride)
        gt.append(boxes[sel])
        uv.append(c2d)
        cams.append(cam)
        planes['calibrated'].append(np.repeat(plane[None], len(sel), 0))
        planes['refined (own)'].append(own)
        for name in camera_sources:
            planes[name].append(camera_maps.get(name, {}).get(camera_key(info)))
        if model_maps is not None:
            sid = info.get('sample_idx', k)
            if sid not in model_maps:
                raise KeyError(f'{where}: no predicted plane map (model_maps has no '
                               f'sample_idx {sid!r})')
            gmap, scale, mstride = model_maps[sid]
            gmap = np.asarray(gmap, np.float64)
            if gmap.ndim != 3 or gmap.shape[-1] != 4 or not np.isfinite(gmap).all():
                raise ValueError(f'{where}: predicted plane map must be finite (Hg, Wg, '
                                 f'4), got shape {gmap.shape}')
            planes['predicted map (model)'].append(gmap)
            map_scale.append((float(scale[0]), float(scale[1]), float(mstride)))
        else:
            map_scale.append(None)
    res = dict(num_objects=int(sum(len(g) for g in gt)), classes=list(classes),
               difficulty=difficulty, iou_thr=iou_thr, stride=stride, rows=[], skipped={})
    if not gt:
        return res
    gt_all = np.concatenate(gt)
    rng = np.random.default_rng(seed)
    for noise in noise_px:
        noisy = [c + rng.normal(0.0, noise, c.shape) if noise > 0 else c for c in uv]
        for source, per_frame in planes.items():
            if any(p is None for p in per_frame):  # no training frame of a camera
                continue
            moved = []
            for f, (boxes, c) in enumerate(zip(gt, noisy)):
                p = per_frame[f]
                if source == 'predicted map (model)':
                    sx, sy, mstride = map_scale[f]
                    pl = _sample(p, c * np.array([sx, sy]), mstride)
                else:
                    pl = p if p.ndim == 2 else _sample(p, c, stride)
                moved.append(_move_to_plane(boxes, c, cams[f], pl))
            moved = np.concatenate(moved)
            ok = np.isfinite(moved).all(1)
            err = np.abs(moved[ok, 2] - gt_all[ok, 2])
            iou = _iou3d(gt_all, np.where(ok[:, None], moved, np.nan))
            has = len(err) > 0
            res['rows'].append(dict(
                source=source, noise_px=float(noise),
                depth_err_median=float(np.median(err)) if has else None,
                depth_err_p90=float(np.percentile(err, 90)) if has else None,
                frac_iou=float(np.mean(iou >= iou_thr))))
            res['skipped'][source] = int((~ok).sum())
    return res


def format_ground_oracle(res: Mapping) -> str:
    lines = [f"Ground-plane depth oracle: {res['num_objects']} {'/'.join(res['classes'])} "
             f"objects ({res['difficulty']}), true centre + Gaussian noise, true size and "
             f"heading; plane maps at stride {res['stride']}",
             f"{'plane source':<30}{'noise px':>9}{'|dz| med m':>12}{'|dz| p90 m':>12}"
             f"{'IoU3D>=' + format(res['iou_thr'], '.2f'):>14}",
             '-' * 77]
    for r in res['rows']:
        med = '-' if r['depth_err_median'] is None else f"{r['depth_err_median']:.2f}"
        p90 = '-' if r['depth_err_p90'] is None else f"{r['depth_err_p90']:.2f}"
        lines.append(f"{r['source']:<30}{r['noise_px']:>9.1f}{med:>12}{p90:>12}"
                     f"{100 * r['frac_iou']:>13.1f}%")
    return '\n'.join(lines)


def predicted_ground_maps(model, dataset, max_frames: Optional[int] = None) -> Dict:
    """A model's predicted plane maps of a dataset's frames, for ``model_maps`` of
    :func:`ground_depth_oracle`: ``{sample_idx: (map (Hg, Wg, 4) numpy, (sx, sy),
    stride)}``.  ``dataset`` gives test-pipeline samples (image and metainfo);
    ``model`` is a MonoGAE in eval mode with a plane-map ground module."""
    import torch
    from mmengine.dataset import pseudo_collate
    out = {}
    n = len(dataset) if max_frames is None else min(len(dataset), int(max_frames))
    with torch.no_grad():
        for i in range(n):
            data = model.data_preprocessor(pseudo_collate([dataset[i]]), False)
            sample = model.predict(data['inputs'], data['data_samples'])[0]
            if 'pred_ground_map' not in sample or sample.pred_ground_map.shape[0] != 4:
                raise ValueError('predicted_ground_maps: the model predicts no plane map '
                                 '(ground_repr refined or equation)')
            meta = sample.metainfo
            gmap = sample.pred_ground_map.permute(1, 2, 0).cpu().numpy()
            sf = np.asarray(meta.get('scale_factor', (1.0, 1.0)), np.float64).reshape(-1)
            sf = np.repeat(sf, 2) if sf.size == 1 else sf[:2]
            in_h, in_w = meta.get('batch_input_shape', meta['img_shape'][:2])
            out[meta['sample_idx']] = (gmap, (float(sf[0]), float(sf[1])),
                                       float(in_h) / gmap.shape[0])
    return out

"""Write images of a dataset's training samples with the 3D boxes and the ground map.

    python tools/browse_dataset.py CONFIG --out DIR [--num N] [--split train|val]
        [--plain-boxes] [--cfg-options key=value ...]

Runs the config's train pipeline with the random flip off, stopping before packing, and
draws on the network input image:

* the ground-truth 3D boxes (class colours) standing on the frame's ground plane
  ``denorm`` (upright along its normal, heading projected onto it:
  ``monogae.ground.ground_aligned_corners``); ``--plain-boxes`` draws the yaw-only
  ``CameraInstance3DBoxes`` instead (they lean by the camera's pitch); and the
  annotated 2D boxes (thin white);
* the ground map of ``GenerateGroundPlaneMap`` as a colour overlay: for the plane modes
  (``refined``/``equation``) the height (m) of each cell's ground point (the ray through
  the cell centre intersected with the cell's plane) above the global plane G, i.e. how
  far the refined ground departs from G (blue below, red above, +-0.5 m full scale);
  for ``depth`` the ground depth;
* a header with the frame id, the camera height and pitch of G.
"""
import argparse
import copy
import os
import os.path as osp
import sys

import numpy as np


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('config')
    p.add_argument('--out', required=True, help='output folder for the PNGs')
    p.add_argument('--num', type=int, default=10, help='number of frames (default 10)')
    p.add_argument('--split', default='train', choices=['train', 'val'],
                   help='which dataloader\'s dataset (annotations are needed)')
    p.add_argument('--range', type=float, default=0.5, help='overlay full scale (m)')
    p.add_argument('--plain-boxes', action='store_true',
                   help='draw the yaw-only camera boxes instead of boxes standing on the '
                   'ground plane')
    p.add_argument('--cfg-options', nargs='+', default=[], help='key=value overrides')
    return p.parse_args(argv)


def _parse_options(opts):
    from mmengine.config import DictAction
    ns = argparse.Namespace()
    DictAction(option_strings=[], dest='o')(None, ns, opts)
    return ns.o


def build_browse_dataset(cfg, split='train'):
    """The config's dataset with the train pipeline minus flip and packing."""
    from mmengine.registry import init_default_scope
    from mmdet3d.registry import DATASETS
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    ds_cfg = copy.deepcopy((cfg.train_dataloader if split == 'train' else cfg.val_dataloader).dataset)
    pipeline = []
    for t in cfg.train_pipeline if 'train_pipeline' in cfg else ds_cfg.pipeline:
        t = copy.deepcopy(t)
        if t['type'].startswith('Pack'):
            continue
        if 'Flip' in t['type']:
            t['flip_ratio'] = 0.0
        pipeline.append(t)
    ds_cfg.pipeline = pipeline
    ds_cfg.test_mode = False
    ds_cfg.filter_empty_gt = False
    return DATASETS.build(ds_cfg)


def ground_overlay(img, gmap, gmask, cam2img, plane, stride, full_scale=0.5, alpha=0.45):
    """Blend the per-cell ground map (see module doc) over ``img`` (BGR uint8)."""
    import cv2
    from monogae.ground import backproject_to_plane, grid_centers, point_plane_height
    h, w = img.shape[:2]
    hg, wg = gmap.shape[:2]
    centers = grid_centers((h, w), stride)[:hg, :wg]
    if gmap.shape[2] == 4:
        pts, _, ok = backproject_to_plane(centers, cam2img, gmap.astype(np.float64))
        pts = np.asarray(pts).reshape(-1, 3)
        vals = np.full(hg * wg, np.nan)
        ok = np.asarray(ok).reshape(-1)
        vals[ok] = point_plane_height(pts[ok], plane)
        t = np.clip(np.nan_to_num(vals) / full_scale, -1, 1)
        col = np.zeros((hg * wg, 3))
        col[:, 2] = np.where(t > 0, 255 * t, 0)  # red above G
        col[:, 0] = np.where(t < 0, -255 * t, 0)  # blue below G
        col[:, 1] = 255 * (1 - np.abs(t)) * 0.6
        valid = np.isfinite(vals) & gmask.reshape(-1)
        legend = f'ground map: height above G +-{full_scale:.2f} m (blue below, red above)'
    else:
        d = gmap.reshape(-1).astype(np.float64)
        valid = gmask.reshape(-1) & (d > 0)
        t = np.clip(np.log(np.clip(d, 1, None)) / np.log(200.0), 0, 1)
        col = np.stack([255 * (1 - t), 80 * np.ones_like(t), 255 * t], 1)
        legend = 'ground map: depth (log, 1-200 m)'
    col[~valid] = 0
    cells = col.reshape(hg, wg, 3).astype(np.uint8)
    strength = np.abs(t) if gmap.shape[2] == 4 else np.ones_like(t)
    alpha_map = (valid * (0.15 + (alpha - 0.15) * strength)).reshape(hg, wg).astype(np.float32)
    big = cv2.resize(cells, (wg * stride, hg * stride), interpolation=cv2.INTER_NEAREST)[:h, :w]
    a = cv2.resize(alpha_map, (wg * stride, hg * stride), interpolation=cv2.INTER_NEAREST)[:h, :w]
    out = (img.astype(np.float32) * (1 - a[..., None]) + big.astype(np.float32) * a[..., None])
    return out.astype(np.uint8), legend


def render(results, classes, stride, full_scale, ground_aligned=True):
    import cv2
    from monogae.ground import plane_to_pose
    from monogae.visualization.draw import draw_boxes_2d, draw_boxes_3d
    img = np.ascontiguousarray(results['img']).astype(np.uint8)
    cam2img = np.asarray(results['cam2img'], dtype=np.float64)
    plane = np.asarray(results['denorm'], dtype=np.float64)
    legend = 'no ground map in the pipeline'
    if 'gt_ground_map' in results:
        img, legend = ground_overlay(img, np.asarray(results['gt_ground_map']),
                                     np.asarray(results['gt_ground_mask']), cam2img, plane,
                                     stride, full_scale)
    boxes = results['gt_bboxes_3d']
    boxes = boxes.tensor.numpy() if hasattr(boxes, 'tensor') else np.asarray(boxes)
    labels = np.asarray(results.get('gt_labels_3d', np.zeros(len(boxes), int)))
    img = draw_boxes_2d(img, results.get('gt_bboxes', np.zeros((0, 4))))
    if len(boxes):
        img = draw_boxes_3d(img, boxes, cam2img, labels=labels, thickness=1,
                            texts=[classes[i] for i in labels],
                            plane=plane if ground_aligned else None)
    height, pitch, roll = plane_to_pose(plane, degrees=True)
    head = (f"{results.get('frame_id', results.get('sample_idx'))}  G: camera height "
            f'{float(height):.2f} m, pitch {float(pitch):.1f} deg, roll {float(roll):.1f} deg, '
            f'{len(boxes)} objects')
    legend += '; boxes on G' if ground_aligned else '; plain boxes'
    bar = np.zeros((34, img.shape[1], 3), np.uint8)
    cv2.putText(bar, head, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bar, legend, (4, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (200, 200, 200), 1,
                cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def main(argv=None):
    args = parse_args(argv)
    import cv2
    from mmengine.config import Config
    import monogae  # noqa: F401  (registers the plugin)
    cfg = Config.fromfile(args.config)
    if args.cfg_options:
        cfg.merge_from_dict(_parse_options(args.cfg_options))
    ds = build_browse_dataset(cfg, args.split)
    stride = 16
    for t in ds.pipeline.transforms:
        if type(t).__name__ == 'GenerateGroundPlaneMap':
            stride = t.stride
    classes = ds.metainfo['classes']
    os.makedirs(args.out, exist_ok=True)
    n = min(args.num, len(ds))
    for i in range(n):
        results = ds[i]
        img = render(results, classes, stride, args.range,
                     ground_aligned=not args.plain_boxes)
        name = str(results.get('frame_id', results.get('sample_idx', i)))
        path = osp.join(args.out, f'{name}.png')
        if not cv2.imwrite(path, img):
            print(f'error: could not write {path}', file=sys.stderr)
            return 1
    print(f'[browse_dataset] wrote {n} images to {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

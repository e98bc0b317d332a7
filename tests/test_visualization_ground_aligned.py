"""Drawn boxes stand on the ground: ground-aligned boxes cover the rendered objects of
synthetic frames better than the plain yaw-only boxes; the hook, render_sample and the
bird's-eye view use the frame's (original) ground plane.

``python tests/test_visualization_ground_aligned.py --picture PNG`` writes the picture of
the README (docs/images/ground_aligned_boxes.png).
"""
import os.path as osp

import mmengine
import numpy as np
import pytest
import torch

from monogae.ground import camera_to_ground_points, ground_aligned_corners
from monogae.visualization import (bev_footprints, box_corners, draw_boxes_3d,
                                   original_plane, project, render_sample)

ROPE3D_DENORM = np.array([-0.0109, -0.9771, -0.2124, 7.0044])
K = np.array([[500., 0, 240, 0], [0, 500., 135, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def _quiet(*a, **k):
    pass


def make_val_split(root, frames=8, seed=3, scale=0.25):
    """A small synthetic DAIR-V2X-I val split (generator + converter, as
    tools/make_synthetic.py and tools/create_data.py do); returns (info, image folder)."""
    from monogae.datasets import convert_dair_v2x_i
    from monogae.datasets.synthetic import make_synthetic
    raw, out = osp.join(root, 'raw'), osp.join(root, 'infos')
    make_synthetic('dair-v2x-i', raw, frames=1, seed=seed, val_frames=frames, sites=4,
                   scale=scale, verbose=False)
    convert_dair_v2x_i(raw, out, split_file=osp.join(raw, 'split.json'), workers=1, log=_quiet)
    return mmengine.load(osp.join(out, 'dair_v2x_i_infos_val.pkl')), out


def _iou(a, b):
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def drawn_rect(box, cam2img, hw, plane, up=4):
    """Bounding rectangle (continuous pixels of the image) of the pixels
    ``draw_boxes_3d`` paints for one box alone, or None when nothing is drawn.  Drawn on
    an ``up`` times larger canvas (intrinsics scaled, as for a resize), so that the
    lines' width (1-3 px) does not dominate the small objects of the 480x270 frames."""
    # only the part of the image around the box is drawn (a crop: the intrinsics are
    # shifted by the crop's corner), the image borders still clip it
    r = projected_rect(box, cam2img, hw, plane)
    if r is None:
        return None
    x0, y0 = max(0, int(r[0]) - 4), max(0, int(r[1]) - 4)
    x1, y1 = min(hw[1], int(r[2]) + 5), min(hw[0], int(r[3]) + 5)
    cam = np.asarray(cam2img, np.float64).copy()
    cam[0] -= x0 * cam[2]
    cam[1] -= y0 * cam[2]
    cam[:2] *= up
    canvas = draw_boxes_3d(np.zeros(((y1 - y0) * up, (x1 - x0) * up, 3), np.uint8), box[None],
                           cam, colors=(255, 255, 255), thickness=1, plane=plane)
    ys, xs = np.nonzero(canvas.max(-1) > 127)
    if not len(xs):
        return None
    return [x0 + xs.min() / up, y0 + ys.min() / up, x0 + (xs.max() + 1.0) / up,
            y0 + (ys.max() + 1.0) / up]


def projected_rect(box, cam2img, hw, plane):
    """Bounding rectangle of the projected drawing corners, clipped to the image."""
    uv, z = project(box_corners(box[None], plane)[0], cam2img)
    if (z < 0.1).any():
        return None
    h, w = hw
    return [np.clip(uv[:, 0].min(), 0, w), np.clip(uv[:, 1].min(), 0, h),
            np.clip(uv[:, 0].max(), 0, w), np.clip(uv[:, 1].max(), 0, h)]


def coverage(info):
    """IoU of each labelled object's drawn / projected box rectangle with its 2D box."""
    out = {k: [] for k in ('drawn_plain', 'drawn_ground', 'proj_plain', 'proj_ground')}
    for frame in info['data_list']:
        cam = frame['images']['CAM2']
        cam2img, hw = np.asarray(cam['cam2img']), (cam['height'], cam['width'])
        plane = np.asarray(frame['denorm'], np.float64)
        for inst in frame['instances']:
            if inst['bbox_label_3d'] < 0:
                continue
            box = np.asarray(inst['bbox_3d'], np.float64)
            rects = {k: f(box, cam2img, hw, p) for k, f, p in (
                ('drawn_plain', drawn_rect, None), ('drawn_ground', drawn_rect, plane),
                ('proj_plain', projected_rect, None), ('proj_ground', projected_rect, plane))}
            if any(r is None for r in rects.values()):
                continue
            for k, r in rects.items():
                out[k].append(_iou(r, inst['bbox']))
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture(scope='module')
def val_split(tmp_path_factory):
    return make_val_split(str(tmp_path_factory.mktemp('ground_aligned')))


def test_ground_aligned_boxes_cover_the_rendered_objects_better(val_split):
    info, _ = val_split
    iou = coverage(info)
    n = len(iou['drawn_plain'])
    med = {k: float(np.median(v)) for k, v in iou.items()}
    print(f"\n[ground-aligned drawing] {len(info['data_list'])} synthetic val frames, "
          f'{n} objects: median IoU of the drawn box\'s bounding rectangle with the 2D box: '
          f"plain {med['drawn_plain']:.3f}, ground-aligned {med['drawn_ground']:.3f}; "
          f"of the projected corners: plain {med['proj_plain']:.3f}, ground-aligned "
          f"{med['proj_ground']:.3f}")
    assert n >= 50
    assert med['drawn_ground'] > med['drawn_plain']
    assert med['proj_ground'] > med['proj_plain']
    assert med['proj_ground'] > 0.9
    # better for most objects, not only in the median
    assert np.mean(iou['proj_ground'] > iou['proj_plain']) > 0.8


def test_level_plane_draws_the_plain_box():
    img = np.zeros((270, 480, 3), np.uint8)
    boxes = np.array([[2.0, 1.5, 20.0, 4.0, 1.5, 1.8, 0.3], [-3, 1.5, 30, 4, 1.5, 1.8, 2.0]])
    plain = draw_boxes_3d(img, boxes, K, colors=(0, 0, 255))
    level = draw_boxes_3d(img, boxes, K, colors=(0, 0, 255), plane=[0, -1, 0, 1.5])
    assert (plain != level).any(-1).mean() < 1e-3  # float32 vs float64 corner rounding
    pitched = draw_boxes_3d(img, boxes, K, colors=(0, 0, 255), plane=ROPE3D_DENORM)
    assert (plain != pitched).any(-1).sum() > 100
    # a non-finite box (a diverged model) is skipped, the others are drawn
    bad = np.concatenate([boxes, [[np.nan, 1.5, 20, 4, 1.5, 1.8, 0]]])
    for plane in (None, ROPE3D_DENORM):
        np.testing.assert_array_equal(
            draw_boxes_3d(img, bad, K, colors=(0, 0, 255), plane=plane),
            draw_boxes_3d(img, boxes, K, colors=(0, 0, 255), plane=plane))


def test_bev_footprints_in_the_ground_frame():
    boxes = np.array([[2.0, 6.0, 20.0, 4.4, 1.5, 1.8, 0.3], [-3, 6.5, 35, 10, 3, 2.5, 2.0]])
    # level plane: ground x/y are camera x/z
    np.testing.assert_allclose(bev_footprints(boxes, [0, -1, 0, 7.0]), bev_footprints(boxes),
                               atol=1e-5)
    fp = bev_footprints(boxes, ROPE3D_DENORM)
    assert fp.shape == (2, 4, 2)
    # a rectangle of sides l, w around the bottom centre's ground x/y
    sides = np.linalg.norm(np.roll(fp, -1, 1) - fp, axis=-1)
    np.testing.assert_allclose(sides[:, [0, 2]], boxes[:, [5, 5]], atol=1e-9)
    np.testing.assert_allclose(sides[:, [1, 3]], boxes[:, [3, 3]], atol=1e-9)
    np.testing.assert_allclose(fp.mean(1), camera_to_ground_points(boxes[:, :3],
                                                                   ROPE3D_DENORM)[:, :2],
                               atol=1e-9)


def test_original_plane_undoes_flip_and_perturbation():
    """The metainfo plane is the network input's; the predictions are in the original
    camera: flip and ExtrinsicPerturbation are undone (the detector's order)."""
    from monogae.transforms import ExtrinsicPerturbation, RandomFlipMono3D
    g = ROPE3D_DENORM / np.linalg.norm(ROPE3D_DENORM[:3])
    r = dict(img=np.zeros((270, 480, 3), np.uint8), img_shape=(270, 480),
             ori_shape=(270, 480), cam2img=K.copy(), denorm=g.astype(np.float32),
             sample_idx=3)
    r = ExtrinsicPerturbation(roll_std=3.0, pitch_std=3.0, seed=1)(r)
    r = RandomFlipMono3D(flip_ratio=1.0)(r)
    assert r['flip'] and np.abs(r['denorm'] - g).max() > 0.02
    meta = {k: r[k] for k in ('denorm', 'flip', 'cam_perturbation')}
    np.testing.assert_allclose(original_plane(meta), g, atol=1e-6)
    np.testing.assert_allclose(original_plane({'denorm': g, 'flip': False}), g, atol=1e-12)
    assert original_plane({}) is None


def test_hook_draws_ground_aligned_with_the_original_plane(tmp_path, monkeypatch):
    import cv2
    from mmengine.structures import InstanceData
    from mmdet3d.structures import CameraInstance3DBoxes, Det3DDataSample

    import monogae.visualization.hook as hook_mod
    img_path = str(tmp_path / 'f0.png')
    cv2.imwrite(img_path, np.full((270, 480, 3), 90, np.uint8))
    g = ROPE3D_DENORM / np.linalg.norm(ROPE3D_DENORM[:3])
    flipped = g.copy()
    flipped[0] = -flipped[0]
    sample = Det3DDataSample(metainfo=dict(img_path=img_path, cam2img=K, ori_cam2img=K,
                                           denorm=flipped.astype(np.float32), flip=True))
    pred = InstanceData()
    pred.bboxes_3d = CameraInstance3DBoxes(torch.tensor([[1.0, 6.5, 25.0, 4.4, 1.5, 1.8, 0.2]]))
    pred.scores_3d = torch.tensor([0.05])  # x depth confidence (test_cfg.depth_score)
    pred.cls_scores = torch.tensor([0.9])
    pred.labels_3d = torch.tensor([0])
    sample.pred_instances_3d = pred
    calls = []

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return render_sample(*args, **kwargs)

    monkeypatch.setattr(hook_mod, 'render_sample', spy)

    class Runner:
        log_dir = str(tmp_path)
        dataset_meta = dict(classes=['Car'])

    for aligned in (True, False):
        h = hook_mod.MonoGAEVisualizationHook(draw=True, test_out_dir=str(tmp_path / 'vis'),
                                              ground_aligned=aligned)
        h.after_test_iter(Runner(), 0, outputs=[sample])
    assert len(calls) == 2
    np.testing.assert_allclose(calls[0]['plane'], g, atol=1e-6)
    assert calls[0]['ground_aligned'] and calls[1]['plane'] is None
    # drawn and labelled with the class probability, not the lower 3D score
    assert float(calls[0]['pred_scores'][0]) == pytest.approx(0.9)
    assert osp.isfile(tmp_path / 'vis' / 'f0_boxes.png')
    assert calls[0]['class_names'] == ['Car']

    # class names from the test loop's dataset when the runner has no dataset_meta
    # (mmengine's Runner in test mode)
    class Loop:
        class dataloader:
            class dataset:
                metainfo = dict(classes=['Car', 'Cyclist'])

    class BareRunner:
        log_dir = str(tmp_path)
        test_loop = Loop()

    h = hook_mod.MonoGAEVisualizationHook(draw=True, test_out_dir=str(tmp_path / 'vis2'))
    h.after_test_iter(BareRunner(), 0, outputs=[sample])
    assert calls[-1]['class_names'] == ['Car', 'Cyclist']


def test_render_sample_ground_aligned_and_plain(tmp_path):
    img = np.full((270, 480, 3), 90, np.uint8)
    boxes = np.array([[1.0, 6.5, 40.0, 4.4, 1.5, 1.8, 0.2]])
    pa = render_sample(str(tmp_path / 'a'), 'f', img, K, pred_boxes=boxes,
                       pred_scores=np.array([0.9]), pred_labels=np.array([0]), gt_boxes=boxes,
                       plane=ROPE3D_DENORM, draw_scale=1.0)
    pb = render_sample(str(tmp_path / 'b'), 'f', img, K, pred_boxes=boxes,
                       pred_scores=np.array([0.9]), pred_labels=np.array([0]), gt_boxes=boxes,
                       plane=ROPE3D_DENORM, ground_aligned=False, draw_scale=1.0)
    import cv2
    a, b = cv2.imread(pa['boxes']), cv2.imread(pb['boxes'])
    assert (a != b).any(-1).sum() > 100
    # each drawing is where its corners project (up to the lines' width, 2-3 px)
    for pic, corners in ((a, ground_aligned_corners(boxes, ROPE3D_DENORM)[0]),
                         (b, box_corners(boxes)[0])):
        uv, _ = project(corners, K)
        ys, xs = np.nonzero((pic != img).any(-1))
        assert abs(xs.min() - uv[:, 0].min()) < 4 and abs(ys.max() - uv[:, 1].max()) < 4
    # small images are drawn at twice their size (readable boxes and scores), the boxes
    # where the scaled camera projects them
    pc = render_sample(str(tmp_path / 'c'), 'f', img, K, pred_boxes=boxes,
                       pred_scores=np.array([0.9]), pred_labels=np.array([0]),
                       gt_boxes=boxes, plane=ROPE3D_DENORM)
    c = cv2.imread(pc['boxes'])
    assert c.shape == (540, 960, 3)
    uv, _ = project(ground_aligned_corners(boxes, ROPE3D_DENORM)[0], K)
    ys, xs = np.nonzero((c != 90).any(-1))
    assert abs(xs.min() - 2 * uv[:, 0].min()) < 5 and abs(ys.max() - 2 * uv[:, 1].max()) < 5


# ------------------------------------------------------------- the README picture
def write_picture(path, root, frame_index=1, scale=0.5, seed=11, colors=192):
    """One synthetic frame: ground truth standing on the ground (green) and the plain
    yaw-only boxes (magenta), with the annotated 2D boxes (thin white).  Written as a
    palette PNG of ``colors`` colours (keeps the file small)."""
    import cv2
    from PIL import Image
    info, base = make_val_split(root, frames=4, seed=seed, scale=scale)
    frames = info['data_list']
    if frame_index is None:  # the frame with the most labelled objects
        frame_index = int(np.argmax([sum(i['bbox_label_3d'] >= 0 for i in f['instances'])
                                     for f in frames]))
    f = frames[frame_index]
    img = cv2.imread(osp.join(base, f['images']['CAM2']['img_path']))
    cam2img = np.asarray(f['images']['CAM2']['cam2img'])
    plane = np.asarray(f['denorm'], np.float64)
    inst = [i for i in f['instances'] if i['bbox_label_3d'] >= 0]
    boxes = np.array([i['bbox_3d'] for i in inst])
    for i in inst:
        b = np.round(i['bbox']).astype(int)
        cv2.rectangle(img, (b[0], b[1]), (b[2], b[3]), (255, 255, 255), 1)
    img = draw_boxes_3d(img, boxes, cam2img, colors=(255, 0, 255), thickness=1)
    img = draw_boxes_3d(img, boxes, cam2img, colors=(0, 220, 0), thickness=1, plane=plane)
    from monogae.ground import plane_to_pose
    h, p, r = plane_to_pose(plane, degrees=True)
    bar = np.zeros((44, img.shape[1], 3), np.uint8)
    cv2.putText(bar, f'synthetic frame {f["frame_id"]}: camera height {float(h):.1f} m, '
                f'pitch {float(p):.1f} deg, roll {float(r):.1f} deg', (6, 17),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bar, 'green: box standing on the ground plane   magenta: plain yaw-only box   '
                'white: annotated 2D box', (6, 37), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (200, 200, 200), 1, cv2.LINE_AA)
    out = np.concatenate([bar, img], 0)
    pal = Image.fromarray(out[..., ::-1].copy())
    pal = pal.quantize(colors=colors, dither=Image.Dither.NONE)
    pal.save(path, optimize=True)
    return path, f['frame_id'], len(inst)


if __name__ == '__main__':
    import argparse
    import tempfile
    ap = argparse.ArgumentParser(description='write the ground-aligned boxes picture')
    ap.add_argument('--picture', required=True)
    ap.add_argument('--frame', type=int, default=1, help='index in the val split '
                    '(-1: the frame with the most objects)')
    ap.add_argument('--scale', type=float, default=0.5)
    ap.add_argument('--seed', type=int, default=11)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        print(write_picture(a.picture, tmp, None if a.frame < 0 else a.frame, a.scale, a.seed))

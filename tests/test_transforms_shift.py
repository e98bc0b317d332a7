"""RandomShiftMono3D keeps image, intrinsics, plane and labels consistent."""
import copy

import numpy as np
import pytest
import torch
from mmengine.registry import DefaultScope

from monogae.ground import project_points
from monogae.transforms import GenerateGroundPlaneMap, RandomShiftMono3D, make_results

KITTI_P2 = np.array([[721.5, 0.0, 464.0, 44.86], [0.0, 721.5, 250.0, 0.2163],
                     [0.0, 0.0, 1.0, 0.002746], [0.0, 0.0, 0.0, 1.0]])


@pytest.fixture(autouse=True)
def _mmdet3d_scope():
    with DefaultScope.overwrite_default_scope('mmdet3d'):
        yield


@pytest.fixture(params=['plain', 'kitti_p2'])
def results(request):
    cam = None if request.param == 'plain' else KITTI_P2
    return make_results(30, seed=4, cam2img=cam, bump=0.3)


def _project_gravity(r):
    return project_points(r['gt_bboxes_3d'].gravity_center.numpy().astype(np.float64),
                          r['cam2img'])[0]


@pytest.mark.parametrize('dx, dy', [(5, -3), (-7, 0), (0, 6)])
def test_shift_moves_image_camera_and_labels_together(results, dx, dy):
    r = RandomShiftMono3D(max_shift=8).shift(copy.deepcopy(results), dx, dy)
    h, w = results['img'].shape[:2]
    img0, img1 = results['img'], r['img']
    # content moved by (dx, dy); the uncovered band is the border value
    np.testing.assert_array_equal(img1[max(0, dy):h + min(0, dy), max(0, dx):w + min(0, dx)],
                                  img0[max(0, -dy):h - max(0, dy), max(0, -dx):w - max(0, dx)])
    if dx > 0:
        assert (img1[:, :dx] == 0).all()
    if dy < 0:
        assert (img1[dy:] == 0).all()
    # the camera moved with the image: gravity centres project onto the new centres
    np.testing.assert_allclose(_project_gravity(r), r['centers_2d'], atol=2e-3)
    np.testing.assert_allclose(r['centers_2d'], results['centers_2d'] + [dx, dy], atol=1e-4)
    p0, p1 = results['cam2img'], r['cam2img']
    assert p1[0, 2] == pytest.approx(p0[0, 2] + dx) and p1[1, 2] == pytest.approx(p0[1, 2] + dy)
    assert p1[0, 3] == pytest.approx(p0[0, 3] + dx * p0[2, 3])
    np.testing.assert_array_equal(r['ori_cam2img'], p0)
    # 3D is untouched
    np.testing.assert_array_equal(r['gt_bboxes_3d'].tensor.numpy(),
                                  results['gt_bboxes_3d'].tensor.numpy())
    np.testing.assert_array_equal(r['denorm'], results['denorm'])
    # 2D boxes shifted and clipped
    b = results['gt_bboxes'] + np.array([dx, dy, dx, dy], np.float32)
    b[:, 0::2], b[:, 1::2] = b[:, 0::2].clip(0, w), b[:, 1::2].clip(0, h)
    keep = (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    np.testing.assert_allclose(r['gt_bboxes'], b[keep], atol=1e-4)
    assert r['shift_offset'] == (dx, dy)
    hom = np.asarray(r['homography_matrix'])
    np.testing.assert_allclose(hom @ [10.0, 20.0, 1.0], [10 + dx, 20 + dy, 1.0])


def test_shifted_ground_depth_map_is_the_shifted_map(results):
    """The ground depth map (the camera ray of every cell against the plane) of the
    shifted frame is the frame's map moved by whole cells: the camera moved with the
    image, so a shifted pixel keeps its ray."""
    stride = 8
    gen = GenerateGroundPlaneMap(mode='depth', stride=stride)
    m = gen(copy.deepcopy(results))
    r = gen(RandomShiftMono3D().shift(copy.deepcopy(results), 2 * stride, -stride))
    np.testing.assert_allclose(r['gt_ground_map'][:-1, 2:], m['gt_ground_map'][1:, :-2],
                               rtol=1e-5)
    np.testing.assert_array_equal(r['gt_ground_mask'][:-1, 2:], m['gt_ground_mask'][1:, :-2])
    assert m['gt_ground_mask'].mean() > 0.3


def test_objects_shifted_out_are_dropped_everywhere():
    r0 = make_results(30, img_hw=(192, 320), seed=4, bump=0.3)
    # a narrow box at the right border leaves the image with a shift of 6 to the right
    r0['gt_bboxes'][0] = [316.0, 50.0, 320.0, 80.0]
    b = r0['gt_bboxes'] + np.array([6, 0, 6, 0], np.float32)
    keep = np.minimum(b[:, 2], 320) > np.maximum(b[:, 0], 0)
    assert not keep[0] and keep.sum() >= 10
    t = RandomShiftMono3D(max_shift=8)
    r = t.shift(copy.deepcopy(r0), 6, 0)
    assert t.num_dropped == int((~keep).sum())
    for key in ('gt_bboxes', 'gt_bboxes_labels', 'gt_labels_3d', 'centers_2d', 'depths'):
        assert len(r[key]) == keep.sum(), key
    np.testing.assert_array_equal(r['depths'], np.asarray(r0['depths'])[keep])
    np.testing.assert_array_equal(r['gt_bboxes_3d'].tensor.numpy(),
                                  r0['gt_bboxes_3d'].tensor.numpy()[keep])
    np.testing.assert_allclose(_project_gravity(r), r['centers_2d'], atol=2e-3)


def test_random_draws_cover_the_range_and_prob():
    np.random.seed(0)
    t = RandomShiftMono3D(max_shift=(3, 1))
    d = np.array([t.draw() for _ in range(400)])
    assert set(d[:, 0]) == set(range(-3, 4)) and set(d[:, 1]) == {-1, 0, 1}
    t0 = RandomShiftMono3D(max_shift=5, prob=0.0)
    assert all(t0.draw() == (0, 0) for _ in range(50))


def test_transform_without_objects():
    r0 = make_results(0, img_hw=(64, 96), seed=1, with_3d=False)
    r = RandomShiftMono3D(max_shift=4)(copy.deepcopy(r0))
    assert r['img'].shape == r0['img'].shape and 'shift_offset' in r


@pytest.mark.parametrize('kwargs', [dict(max_shift=-1), dict(max_shift=2.5),
                                    dict(max_shift=(1, 2, 3)), dict(prob=1.5)])
def test_bad_settings(kwargs):
    with pytest.raises(ValueError, match='RandomShiftMono3D'):
        RandomShiftMono3D(**kwargs)


def test_missing_image():
    with pytest.raises(KeyError, match='img'):
        RandomShiftMono3D()(dict(sample_idx=3))

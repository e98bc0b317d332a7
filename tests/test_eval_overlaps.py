"""CPU box overlaps with KITTI semantics (monogae.evaluation.overlaps)."""
import cv2
import numpy as np
import pytest

from monogae.evaluation.overlaps import (batched_frame_overlaps,
                                         bev_box_overlap, d3_box_overlap,
                                         rotated_bev_intersection)


def kitti_corners(box):
    """Corners of a BEV box [x, z, l, w, ry] with the formula of mmdet3d's
    rotate_iou kernel: (x + c dx + s dz, z - s dx + c dz)."""
    x, z, l, w, ry = box
    c, s = np.cos(ry), np.sin(ry)
    pts = []
    for dx, dz in ((-l / 2, -w / 2), (-l / 2, w / 2), (l / 2, w / 2),
                   (l / 2, -w / 2)):
        pts.append((x + c * dx + s * dz, z - s * dx + c * dz))
    return np.array(pts, dtype=np.float32)


def polygon_inter(b1, b2):
    area, _ = cv2.intersectConvexConvex(kitti_corners(b1), kitti_corners(b2))
    return max(float(area), 0.0)


def test_axis_aligned_and_rotated_values():
    a = np.array([[0.0, 10.0, 4.0, 2.0, 0.0]])
    shifted = np.array([[1.0, 10.0, 4.0, 2.0, 0.0]])  # along length
    turned = np.array([[0.0, 10.0, 4.0, 2.0, np.pi / 2]])
    assert bev_box_overlap(a, a)[0, 0] == pytest.approx(1.0, abs=1e-6)
    # intersection 3 x 2 = 6, union 8 + 8 - 6 = 10
    assert bev_box_overlap(a, shifted)[0, 0] == pytest.approx(0.6, abs=1e-5)
    # a cross: intersection 2 x 2 = 4, union 12
    assert bev_box_overlap(a, turned)[0, 0] == pytest.approx(1 / 3, abs=1e-5)
    far = np.array([[30.0, 10.0, 4.0, 2.0, 0.3]])
    assert bev_box_overlap(a, far)[0, 0] == 0.0


def test_rotation_convention_matches_kitti_kernel_formula():
    """Random asymmetric pairs: mmcv (with a = -ry) equals the polygon
    intersection of corners built with KITTI's rotation formula.  A wrong
    sign of the angle fails this."""
    rng = np.random.default_rng(3)
    b1 = np.c_[rng.uniform(-2, 2, 40), rng.uniform(8, 12, 40),
               rng.uniform(1, 5, 40), rng.uniform(0.5, 2.5, 40),
               rng.uniform(-np.pi, np.pi, 40)]
    b2 = b1 + np.c_[rng.normal(0, 0.8, (40, 2)), rng.normal(0, 0.3, (40, 2)),
                    rng.normal(0, 0.6, 40)]
    b2[:, 2:4] = np.abs(b2[:, 2:4]) + 0.2
    inter = rotated_bev_intersection(b1, b2)
    expected = np.array([[polygon_inter(p, q) for q in b2] for p in b1])
    assert np.abs(inter - expected).max() < 2e-3
    assert (expected > 0.1).sum() > 40  # the test covers overlapping pairs
    # the opposite angle sign gives different areas for these pairs
    flipped = b1.copy()
    flipped[:, 4] *= -1
    wrong = np.array([[polygon_inter(p, q) for q in b2] for p in flipped])
    assert np.abs(wrong - expected).max() > 0.5


def test_criterion_semantics():
    a = np.array([[0.0, 0.0, 4.0, 2.0, 0.0]])  # area 8
    b = np.array([[1.0, 0.0, 2.0, 2.0, 0.0]])  # area 4, inside a from 0..2
    inter = 4.0
    assert bev_box_overlap(a, b, 2)[0, 0] == pytest.approx(inter, abs=1e-5)
    assert bev_box_overlap(a, b, 0)[0, 0] == pytest.approx(inter / 8, 1e-5)
    assert bev_box_overlap(a, b, 1)[0, 0] == pytest.approx(inter / 4, 1e-5)
    assert bev_box_overlap(a, b, -1)[0, 0] == pytest.approx(
        inter / (8 + 4 - inter), abs=1e-5)


def test_d3_height_along_camera_y():
    # bottom at y, spans [y - h, y] (y down)
    a = np.array([[0.0, 2.0, 10.0, 4.0, 1.5, 2.0, 0.0]])
    b = np.array([[0.0, 2.5, 10.0, 4.0, 1.5, 2.0, 0.0]])  # [1.0, 2.5]
    # height overlap [1.0, 2.0] = 1.0, BEV intersection 8 -> 8 m^3
    vol = 4 * 1.5 * 2
    assert d3_box_overlap(a, b)[0, 0] == pytest.approx(8 / (2 * vol - 8),
                                                       abs=1e-5)
    assert d3_box_overlap(a, b, 0)[0, 0] == pytest.approx(8 / vol, abs=1e-5)
    above = b.copy()
    above[0, 1] = 0.5 - 1e-3  # spans [-1.0, 0.5): no height overlap
    assert d3_box_overlap(a, above)[0, 0] == 0.0


def test_batched_equals_per_frame_and_empty_frames():
    rng = np.random.default_rng(0)
    dts, gts = [], []
    for n_d, n_g in [(3, 2), (0, 4), (5, 0), (4, 4)]:
        def boxes(n):
            return np.c_[rng.uniform(-3, 3, n), rng.uniform(1, 2, n),
                         rng.uniform(8, 12, n), rng.uniform(2, 5, n),
                         rng.uniform(1, 2, n), rng.uniform(1, 2, n),
                         rng.uniform(-3, 3, n)]
        dts.append(boxes(n_d))
        gts.append(boxes(n_g))
    out3 = batched_frame_overlaps(dts, gts, 2, device='cpu')
    outb = batched_frame_overlaps([d[:, [0, 2, 3, 5, 6]] for d in dts],
                                  [g[:, [0, 2, 3, 5, 6]] for g in gts], 1,
                                  device='cpu')
    for d, g, o3, ob in zip(dts, gts, out3, outb):
        assert o3.shape == (len(d), len(g)) and ob.shape == o3.shape
        np.testing.assert_allclose(o3, d3_box_overlap(d, g), atol=1e-7)
        np.testing.assert_allclose(
            ob, bev_box_overlap(d[:, [0, 2, 3, 5, 6]], g[:, [0, 2, 3, 5, 6]]),
            atol=1e-7)
    assert any(o.max() > 0.05 for o in out3 if o.size)


def test_bad_input():
    with pytest.raises(ValueError, match='NaN'):
        bev_box_overlap(np.array([[0, 0, np.nan, 1, 0]]), np.zeros((1, 5)))
    with pytest.raises(ValueError, match='shape'):
        d3_box_overlap(np.zeros((2, 5)), np.zeros((1, 7)))
    with pytest.raises(ValueError, match='metric'):
        batched_frame_overlaps([np.zeros((0, 4))], [np.zeros((0, 4))], 5)
    # zero-size boxes overlap nothing instead of producing NaN
    z = np.array([[0.0, 0.0, 0.0, 0.0, 0.0]])
    assert bev_box_overlap(z, z)[0, 0] == 0.0


def test_nearly_coincident_boxes_overlap_fully():
    """mmcv's polygon kernel gives about a third of the area for some nearly coincident
    boxes (mmcv issue #2621); parallel pairs take the common-frame intersection."""
    from mmcv.ops import box_iou_rotated
    import torch
    # a decoded prediction and its object, equal to float32 rounding
    pred = np.array([[4.379497528076172, 6.000000476837158, 34.18325424194336,
                      1.7999999523162842, 1.7000000476837158, 0.6000000238418579,
                      0.08531379699707031]])
    gt = np.array([[4.379497051239014, 6.0, 34.18325424194336, 1.7999999523162842,
                    1.7000000476837158, 0.6000000238418579, 0.08531384915113449]])
    t1 = torch.tensor(pred[:, [0, 2, 3, 5, 6]], dtype=torch.float32)
    t2 = torch.tensor(gt[:, [0, 2, 3, 5, 6]], dtype=torch.float32)
    t1[:, 4], t2[:, 4] = -t1[:, 4], -t2[:, 4]
    raw = float(box_iou_rotated(t1, t2, aligned=True)[0])
    assert raw < 0.5  # the kernel's failure this guards against
    assert d3_box_overlap(pred, gt)[0, 0] == pytest.approx(1.0, abs=1e-5)
    assert bev_box_overlap(pred[:, [0, 2, 3, 5, 6]], gt[:, [0, 2, 3, 5, 6]])[0, 0] == \
        pytest.approx(1.0, abs=1e-5)
    # parallel and shifted by 1 m along the length (ry 0.3): the rectangles' overlap
    ry = 0.3
    a = np.array([[0.0, 1.0, 20.0, 4.0, 1.5, 2.0, ry]])
    b = a.copy()
    b[0, 0] += np.cos(ry)
    b[0, 2] -= np.sin(ry)
    assert d3_box_overlap(a, b)[0, 0] == pytest.approx(3.0 / 5.0, abs=1e-5)

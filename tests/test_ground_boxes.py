"""monogae.ground.boxes: boxes standing on the ground plane and the ground frame."""
import math

import numpy as np
import pytest
import torch
from mmdet3d.structures import CameraInstance3DBoxes

from monogae.ground import (camera_to_ground_boxes, camera_to_ground_points,
                            camera_to_ground_transform, ground_aligned_corners, ground_frame,
                            ground_to_camera_boxes, ground_to_camera_points, ground_yaw_to_ry,
                            plane_to_pose, pose_to_plane, ry_to_ground_yaw)

ROPE3D_DENORM = np.array([-0.0109, -0.9771, -0.2124, 7.0044])
# a unit normal with small integers: n = (2, -6, -3) / 7 (pitch 25.4 deg, roll 18.4 deg)
N7 = np.array([2.0, -6.0, -3.0]) / 7.0
PLANE7 = np.array([*N7, 5.0])


def _random_boxes(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-15, 15, (n, 1)), rng.uniform(2, 8, (n, 1)),
                           rng.uniform(5, 80, (n, 1)), rng.uniform(0.5, 12, (n, 3)),
                           rng.uniform(-2 * np.pi, 2 * np.pi, (n, 1))], 1)


def _expected(center, l, h, w, e_l, e_down, e_w):
    """Corners in mmdet3d's order from the box axes (unit corners - (0.5, 1, 0.5))."""
    unit = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0],
                     [1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]]) - np.array([0.5, 1.0, 0.5])
    return np.array([center + u[0] * l * e_l + u[1] * h * e_down + u[2] * w * e_w
                     for u in unit])


def _devkit_corners(box, plane):
    """The Rope3D devkit's project_3d_ground (show_tools/show_2d3d_box.py), written out
    for camera-frame corners: c2g from the normal, yaw from the rotated heading, the
    bottom-centre box built in the ground frame and rotated back."""
    x, y, z, l, h, w, ry = box
    n = np.asarray(plane[:3], float)
    gx = np.array([1.0, 0, 0]) - n[0] * n
    gx /= np.linalg.norm(gx)
    gy = np.cross(n, gx)
    c2g = np.stack([gx, gy, n])
    theta0 = c2g @ np.array([math.cos(ry), 0, -math.sin(ry)])
    yaw = math.atan2(theta0[1], theta0[0])
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                   [0, 0, 1]])
    local = np.array([[l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2],
                      [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2],
                      [0, 0, 0, 0, h, h, h, h]])
    ground = rz @ local + (c2g @ np.array([x, y, z]))[:, None]
    return (c2g.T @ ground).T


def test_hand_computed_corners_pitched_and_rolled_plane():
    _, pitch, roll = plane_to_pose(PLANE7, degrees=True)
    assert pitch > 20 and roll > 15  # really pitched and rolled
    e_down = -N7
    boxes = np.array([[1.0, 4.0, 20.0, 4.0, 1.5, 2.0, 0.0],
                      [-2.0, 3.0, 30.0, 5.0, 2.0, 1.0, math.pi / 2]])
    # ry = 0: h = (1, 0, 0), h.n = 2/7, h - (h.n) n = (45, 12, 6) / 49
    #   -> e_l = (15, 4, 2) / (7 sqrt 5);
    # e_w = e_l x e_down = (15, 4, 2) x (-2, 6, 3) / (49 sqrt 5) = (0, -49, 98) / (49 sqrt 5)
    e_l0 = np.array([15.0, 4.0, 2.0]) / (7 * math.sqrt(5))
    e_w0 = np.array([0.0, -1.0, 2.0]) / math.sqrt(5)
    # ry = pi/2: h = (0, 0, -1), h.n = 3/7, h - (h.n) n = (-6, 18, -40) / 49
    #   -> e_l = (-3, 9, -20) / (7 sqrt 10);
    # e_w = (-3, 9, -20) x (-2, 6, 3) / (49 sqrt 10) = (147, 49, 0) / (49 sqrt 10)
    e_l1 = np.array([-3.0, 9.0, -20.0]) / (7 * math.sqrt(10))
    e_w1 = np.array([3.0, 1.0, 0.0]) / math.sqrt(10)
    expected = np.stack([_expected(boxes[0, :3], 4.0, 1.5, 2.0, e_l0, e_down, e_w0),
                         _expected(boxes[1, :3], 5.0, 2.0, 1.0, e_l1, e_down, e_w1)])
    got = ground_aligned_corners(boxes, PLANE7)
    assert got.shape == (2, 8, 3) and got.dtype == np.float64
    np.testing.assert_allclose(got, expected, atol=1e-12)
    # an unnormalised, downward-oriented copy of the plane and a per-box (N, 4) plane
    np.testing.assert_allclose(ground_aligned_corners(boxes, -3 * PLANE7), expected, atol=1e-12)
    np.testing.assert_allclose(ground_aligned_corners(boxes, np.stack([PLANE7] * 2)), expected,
                               atol=1e-12)
    # the bottom face (corners 2, 3, 6, 7) lies in the plane through the bottom centre,
    # the top face h above it along n
    for i in range(2):
        base = N7 @ boxes[i, :3]
        np.testing.assert_allclose(got[i, [2, 3, 6, 7]] @ N7, base, atol=1e-12)
        np.testing.assert_allclose(got[i, [0, 1, 4, 5]] @ N7, base + boxes[i, 4], atol=1e-12)
    # the same corner set as the Rope3D devkit's project_3d_ground
    for i in range(2):
        dev = _devkit_corners(boxes[i], PLANE7)
        dist = np.linalg.norm(got[i][:, None] - dev[None], axis=-1)
        assert dist.min(1).max() < 1e-9 and dist.min(0).max() < 1e-9


def test_devkit_convention_on_random_boxes_and_planes():
    boxes = _random_boxes(20, seed=3)
    for k, (p, r) in enumerate([(12.26, -0.64), (8, 5), (20, -10), (-3, 30)]):
        plane = pose_to_plane(6.0 + k, p, r, degrees=True)
        got = ground_aligned_corners(boxes, plane)
        for i in range(len(boxes)):
            dev = _devkit_corners(boxes[i], plane)
            dist = np.linalg.norm(got[i][:, None] - dev[None], axis=-1)
            assert dist.min(1).max() < 1e-9


@pytest.mark.parametrize('plane', [[0, -1, 0, 7.0], [0, -2, 0, 3.0], [0, 1, 0, -7.0]])
def test_level_plane_equals_mmdet3d_corners(plane):
    boxes = _random_boxes(30, seed=1)
    ref = CameraInstance3DBoxes(torch.tensor(boxes, dtype=torch.float64)).corners.double()
    got = ground_aligned_corners(boxes, plane)
    np.testing.assert_allclose(got, ref.numpy(), atol=1e-5)  # mmdet3d rounds to float32
    # torch in, torch out (dtype and device kept), same corner order
    for dtype in (torch.float32, torch.float64):
        t = torch.tensor(boxes, dtype=dtype)
        got_t = ground_aligned_corners(t, torch.tensor(plane, dtype=dtype))
        assert isinstance(got_t, torch.Tensor) and got_t.dtype == dtype
        mm = CameraInstance3DBoxes(t).corners
        torch.testing.assert_close(got_t, mm.to(dtype), atol=2e-5, rtol=1e-5)
    # an mmdet3d box structure is accepted as it is
    boxes3d = CameraInstance3DBoxes(torch.tensor(boxes, dtype=torch.float32))
    got_s = ground_aligned_corners(boxes3d, np.asarray(plane))
    torch.testing.assert_close(got_s, boxes3d.corners, atol=2e-5, rtol=1e-5)


def test_torch_matches_numpy_and_empty():
    boxes = _random_boxes(10, seed=2)
    planes = np.stack([pose_to_plane(7, 12 + i, -3 + i, degrees=True) for i in range(10)])
    ref = ground_aligned_corners(boxes, planes)
    got = ground_aligned_corners(torch.tensor(boxes), torch.tensor(planes))
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-12)
    assert ground_aligned_corners(np.zeros((0, 7)), ROPE3D_DENORM).shape == (0, 8, 3)
    assert camera_to_ground_boxes(np.zeros((0, 7)), ROPE3D_DENORM).shape == (0, 7)


def test_rope3d_car_bottom_face_is_level_on_the_ground():
    """The issue's example: a 4.4 m car pointing away from the camera (ry = pi/2 -> heading
    -z, i.e. along the road) leans by the pitch as a plain box (the ends of its bottom
    face ~0.93 m apart in height), stands on the road as a ground-aligned one."""
    box = np.array([[2.0, 6.0, 30.0, 4.4, 1.5, 1.8, math.pi / 2]])
    n = ROPE3D_DENORM[:3] / np.linalg.norm(ROPE3D_DENORM[:3])
    d = ROPE3D_DENORM[3] / np.linalg.norm(ROPE3D_DENORM[:3])
    plain = CameraInstance3DBoxes(torch.tensor(box)).corners.numpy()[0]
    aligned = ground_aligned_corners(box, ROPE3D_DENORM)[0]
    h_plain = plain[[2, 3, 6, 7]] @ n + d
    h_aligned = aligned[[2, 3, 6, 7]] @ n + d
    _, pitch, _ = plane_to_pose(ROPE3D_DENORM)
    assert h_plain.max() - h_plain.min() == pytest.approx(4.4 * math.sin(pitch), abs=0.02)
    assert h_plain.max() - h_plain.min() > 0.9
    np.testing.assert_allclose(h_aligned, box[0, :3] @ n + d, atol=1e-12)


def test_ground_frame_axes_and_origin():
    for plane in (ROPE3D_DENORM, PLANE7, pose_to_plane(5.0, 15, -8, degrees=True)):
        n = plane[:3] / np.linalg.norm(plane[:3])
        d = plane[3] / np.linalg.norm(plane[:3])
        rot, origin = ground_frame(plane)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        np.testing.assert_allclose(rot[2], n, atol=1e-12)  # z up = the normal
        np.testing.assert_allclose(np.cross(rot[2], rot[0]), rot[1], atol=1e-12)  # y = z x x
        # x = camera x projected onto the plane: perpendicular to n, in span(e_x, n)
        assert abs(rot[0] @ n) < 1e-12 and rot[0, 0] > 0
        assert abs(np.linalg.det(np.stack([rot[0], [1, 0, 0], n]))) < 1e-12
        np.testing.assert_allclose(origin, -d * n, atol=1e-12)  # the camera's foot
        np.testing.assert_allclose(camera_to_ground_points(np.zeros(3), plane), [0, 0, d],
                                   atol=1e-12)
        t = camera_to_ground_transform(plane)
        p = np.array([[1.0, 2.0, 30.0], [-4.0, 6.0, 12.0]])
        np.testing.assert_allclose(p @ t[:3, :3].T + t[:3, 3], camera_to_ground_points(p, plane),
                                   atol=1e-12)
        # ground z is the height above the plane
        np.testing.assert_allclose(camera_to_ground_points(p, plane)[:, 2], p @ n + d,
                                   atol=1e-12)
    # level camera: ground x = camera x, y = camera z, z = d - camera y, yaw = -ry
    p = np.array([[1.0, 2.0, 30.0]])
    np.testing.assert_allclose(camera_to_ground_points(p, [0, -1, 0, 7]), [[1, 30, 5]],
                               atol=1e-12)
    ry = np.array([0.3, -2.0, 3.0])
    np.testing.assert_allclose(ry_to_ground_yaw(ry, [0, -1, 0, 7]), -ry, atol=1e-12)


def test_round_trip_camera_ground_camera():
    boxes = _random_boxes(50, seed=4)
    boxes[:, 6] = (boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi
    for plane in (ROPE3D_DENORM, PLANE7, [0, -1, 0, 6.0]):
        g = camera_to_ground_boxes(boxes, plane)
        assert g.shape == (50, 7)
        np.testing.assert_allclose(g[:, 3:6], boxes[:, [3, 5, 4]])  # l, w, h
        assert np.all(g[:, 6] >= -np.pi) and np.all(g[:, 6] < np.pi)
        back = ground_to_camera_boxes(g, plane)
        np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
        dyaw = (back[:, 6] - boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(dyaw, 0, atol=1e-9)
        np.testing.assert_allclose(ground_yaw_to_ry(ry_to_ground_yaw(boxes[:, 6], plane), plane),
                                   boxes[:, 6], atol=1e-9)
        # the ground box, built in the ground frame, has the ground-aligned corners
        c, s = np.cos(g[:, 6]), np.sin(g[:, 6])
        rz = np.stack([np.stack([c, -s, 0 * c], -1), np.stack([s, c, 0 * c], -1),
                       np.stack([0 * c, 0 * c, 1 + 0 * c], -1)], -2)
        l, w, h = g[:, 3], g[:, 4], g[:, 5]
        # mmdet3d's unit corners in the box axes (e_l, -up, e_w) -> ground (x, y, z)
        unit = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0],
                         [1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]]) - np.array([0.5, 1, 0.5])
        local = np.stack([unit[None, :, 0] * l[:, None],
                          unit[None, :, 2] * w[:, None],  # e_w = e_l x (-up) = R_z(yaw) y
                          -unit[None, :, 1] * h[:, None]], -1)
        ground_corners = np.einsum('nij,nkj->nki', rz, local) + g[:, None, :3]
        np.testing.assert_allclose(ground_to_camera_points(ground_corners, plane),
                                   ground_aligned_corners(boxes, plane), atol=1e-9)
        # points round trip, numpy and torch
        pts = np.random.default_rng(5).normal(size=(4, 6, 3)) * 20
        np.testing.assert_allclose(
            ground_to_camera_points(camera_to_ground_points(pts, plane), plane), pts, atol=1e-9)
        pt = torch.tensor(pts, dtype=torch.float64)
        q = camera_to_ground_points(pt, torch.tensor(plane, dtype=torch.float64))
        assert isinstance(q, torch.Tensor)
        torch.testing.assert_close(ground_to_camera_points(q, plane), pt)
    # torch boxes and per-box planes
    planes = np.stack([pose_to_plane(7, 10 + k % 7, -4 + k % 9, degrees=True) for k in range(50)])
    gt = camera_to_ground_boxes(torch.tensor(boxes), torch.tensor(planes))
    np.testing.assert_allclose(gt.numpy(), camera_to_ground_boxes(boxes, planes), atol=1e-12)
    back = ground_to_camera_boxes(gt, planes)
    np.testing.assert_allclose(back.numpy()[:, :6], boxes[:, :6], atol=1e-9)


def test_bad_input_raises_clear_errors():
    box = _random_boxes(2)
    bad = box.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match='boxes.*NaN'):
        ground_aligned_corners(bad, ROPE3D_DENORM)
    with pytest.raises(ValueError, match='boxes.*NaN'):
        ground_aligned_corners(torch.tensor(bad), ROPE3D_DENORM)
    with pytest.raises(ValueError, match='plane.*NaN'):
        ground_aligned_corners(box, [0, np.nan, 0, 1])
    with pytest.raises(ValueError, match='plane.*zero'):
        ground_aligned_corners(box, [0, 0, 0, 1])
    with pytest.raises(ValueError, match='plane.*zero'):
        camera_to_ground_boxes(torch.tensor(box), torch.zeros(4))
    with pytest.raises(ValueError, match=r'boxes.*\(N, 7\)'):
        ground_aligned_corners(box[:, :6], ROPE3D_DENORM)
    with pytest.raises(ValueError, match=r'boxes.*\(N, 7\)'):
        ground_aligned_corners(box[0], ROPE3D_DENORM)
    with pytest.raises(ValueError, match='plane.*shape'):
        ground_aligned_corners(box, [0, -1, 0])
    with pytest.raises(ValueError, match='plane.*for 2 boxes'):
        ground_aligned_corners(box, np.tile(ROPE3D_DENORM, (3, 1)))
    with pytest.raises(ValueError, match='points.*shape'):
        camera_to_ground_points(np.zeros((4, 2)), ROPE3D_DENORM)
    with pytest.raises(ValueError, match='plane.*parallel to camera x'):
        ground_frame([1.0, 0, 0, 3.0])
    with pytest.raises(ValueError, match='boxes.*cannot be read'):
        ground_aligned_corners([['a'] * 7], ROPE3D_DENORM)

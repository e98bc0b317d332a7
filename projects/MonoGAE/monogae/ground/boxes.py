"""Boxes that stand on the ground: ground-aligned corners and the ground frame.

A roadside camera is pitched (8-20 deg) and rolled against the road.  The mmdet3d
``CameraInstance3DBoxes`` of the info files and of the predictions only turn about
camera y, so drawn as they are they lean by the camera's pitch.  The functions here put
the box upright on the ground plane instead (the convention of the Rope3D devkit,
``project_3d_ground`` in ``show_tools/show_2d3d_box.py``) and convert points and boxes
between the camera frame and the **ground frame**.

Frames and conventions (``docs/conventions.md``):

* camera frame: x right, y down, z forward, metres;
* camera boxes ``(N, 7)`` ``[x, y, z, l, h, w, ry]``: bottom centre ``(x, y, z)``, ``l``
  along the heading ``h(ry) = (cos ry, 0, -sin ry)``, ``h`` the height, ``w`` across;
* plane ``G = (a, b, c, d)``, ``a x + b y + c z + d = 0``; it is normalised here to a unit
  normal ``n`` pointing up (``b < 0``, :func:`monogae.ground.normalize_plane`), so ``d`` is
  the camera height;
* **ground frame** of a plane: origin ``O = -d n``, the foot of the camera centre (the
  camera-frame origin) on the plane; ``z_g = n`` (up); ``x_g`` = camera x projected onto
  the plane, normalised; ``y_g = z_g x x_g`` (right-handed, roughly "forward" for a
  camera that looks along the road).  A camera point ``p`` has ground coordinates
  ``R (p - O)`` with ``R = [x_g; y_g; z_g]`` (rows), so its ground z is its height above
  the plane, ``n . p + d``.  For a level camera (``G = (0, -1, 0, d)``): ground x = camera
  x, ground y = camera z, ground z = -camera y, origin ``d`` below the camera.
* **ground boxes** ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` (the layout of mmdet3d's
  LiDAR / depth boxes): bottom centre in the ground frame, sizes ``l`` (along the
  heading), ``w`` (across), ``h`` (up, along ``n``), ``yaw`` about ground z from ground x,
  counter-clockwise seen from above, wrapped to ``[-pi, pi)``.
* **heading on the ground**: the box's heading is ``h(ry)`` projected onto the plane,
  ``e_l = (h - (h . n) n) / |h - (h . n) n|``; its ground coordinates are
  ``(cos yaw, sin yaw, 0) = R e_l``, i.e. ``yaw = atan2(y_g . h(ry), x_g . h(ry))``.
  Inverse (exact): for the in-plane direction ``g = R^T (cos yaw, sin yaw, 0)``, the
  camera heading is ``v = g - (g_y / b) n`` (``g`` moved along ``n`` into the camera x-z
  plane), ``ry = atan2(-v_z, v_x)``.  Level camera: ``yaw = -ry``.
* **ground-aligned box**: the upright box on the plane with bottom centre ``(x, y, z)``,
  up axis ``n`` and heading ``e_l``; its corners keep mmdet3d's corner order (with the
  box axes ``(e_l, -n, e_w)``, ``e_w = e_l x (-n)``, in the roles of the yaw-only box's
  ``(x, y, z)`` axes), so the plane ``(0, -1, 0, d)`` gives exactly
  ``CameraInstance3DBoxes(boxes).corners``.

All functions take numpy arrays or torch tensors; results have the type of the first
argument (tensors keep their dtype and device; numpy results are float64).  They are
vectorised and validate their input (shape, finiteness, degenerate planes) with a
``ValueError`` that names the argument; for tensors the finiteness check costs one
host synchronisation.
"""
import math
from typing import Tuple, Union

import numpy as np
import torch

from .plane import normalize_plane

Array = Union[np.ndarray, torch.Tensor]

__all__ = ['ground_frame', 'camera_to_ground_transform', 'camera_to_ground_points',
           'ground_to_camera_points', 'camera_to_ground_boxes', 'ground_to_camera_boxes',
           'ground_aligned_corners', 'ground_box_axes', 'ry_to_ground_yaw',
           'ground_yaw_to_ry']

_EPS = 1e-9
# unit corners of mmdet3d's CameraInstance3DBoxes (origin (0.5, 1.0, 0.5)), in its order
_UNIT_CORNERS = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0],
                          [1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]],
                         dtype=np.float64) - np.array([0.5, 1.0, 0.5])


# --------------------------------------------------------------------------- helpers
def _to_array(x, name: str, ref=None):
    """``x`` as float64 numpy (ref None / numpy) or as a tensor like ``ref``."""
    if hasattr(x, 'tensor') and not isinstance(x, (np.ndarray, torch.Tensor)):
        x = x.tensor  # mmdet3d box structures
    if isinstance(ref, torch.Tensor):
        try:
            return torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f'{name}: cannot be read as numbers ({err})') from None
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.double()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f'{name}: cannot be read as numbers ({err})') from None


def _check_finite(x: Array, name: str) -> None:
    ok = bool(torch.isfinite(x).all()) if isinstance(x, torch.Tensor) \
        else bool(np.all(np.isfinite(x)))
    if not ok:
        raise ValueError(f'{name}: contains NaN or inf')


def _is_t(x) -> bool:
    return isinstance(x, torch.Tensor)


def _stack(xs, axis):
    return torch.stack(xs, axis) if _is_t(xs[0]) else np.stack(xs, axis)


def _norm(x: Array) -> Array:
    return torch.linalg.norm(x, dim=-1) if _is_t(x) else np.linalg.norm(x, axis=-1)


def _cross(a: Array, b: Array) -> Array:
    if _is_t(a):
        a, b = torch.broadcast_tensors(a, b)
        return torch.linalg.cross(a, b, dim=-1)
    return np.cross(a, b)


def _dot(a: Array, b: Array) -> Array:
    return (a * b).sum(-1)


def _wrap(angle: Array) -> Array:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _plane(plane, ref=None, name: str = 'plane') -> Array:
    """Validated, normalised, up-oriented ``(..., 4)`` plane (numpy or like ``ref``)."""
    p = _to_array(plane, name, ref)
    if p.ndim == 0 or p.shape[-1] != 4:
        raise ValueError(f'{name}: expected (4,) or (N, 4) plane coefficients (a, b, c, d), '
                         f'got shape {tuple(p.shape)}')
    _check_finite(p, name)
    n = _norm(p[..., :3])
    if bool((n <= _EPS).any()):
        raise ValueError(f'{name}: degenerate plane, the normal (a, b, c) is zero')
    return normalize_plane(p, field=name)


def _boxes(boxes, name: str = 'boxes', ref=None) -> Array:
    b = _to_array(boxes, name, ref)
    if b.ndim != 2 or b.shape[-1] != 7:
        raise ValueError(f'{name}: expected (N, 7) boxes, got shape {tuple(b.shape)}')
    _check_finite(b, name)
    return b


def _broadcast_plane(plane: Array, n: int, name: str = 'plane') -> Array:
    """(N, 4) plane per box from a (4,) or (N, 4) plane."""
    if plane.ndim == 1:
        return plane[None].expand(n, 4) if _is_t(plane) else np.broadcast_to(plane, (n, 4))
    if plane.ndim != 2 or plane.shape[0] not in (1, n):
        raise ValueError(f'{name}: expected (4,) or ({n}, 4) for {n} boxes, got shape '
                         f'{tuple(plane.shape)}')
    if plane.shape[0] == 1:
        return plane.expand(n, 4) if _is_t(plane) else np.broadcast_to(plane, (n, 4))
    return plane


# ------------------------------------------------------------------------ the frame
def _frame(plane: Array, name: str = 'plane') -> Tuple[Array, Array]:
    """(R (..., 3, 3) camera -> ground rotation, O (..., 3) origin in the camera frame)
    of a normalised plane."""
    n, d = plane[..., :3], plane[..., 3]
    ex = torch.zeros_like(n) if _is_t(n) else np.zeros_like(n)
    ex[..., 0] = 1.0
    x = ex - n[..., :1] * n  # camera x minus its component along n
    xn = _norm(x)
    if bool((xn <= 1e-6).any()):
        raise ValueError(f'{name}: the plane normal is parallel to camera x (roll of 90 '
                         'deg): the ground frame\'s x axis is undefined')
    x = x / xn[..., None]
    y = _cross(n, x)
    rot = _stack([x, y, n], -2)
    return rot, -d[..., None] * n


def ground_frame(plane) -> Tuple[Array, Array]:
    """Axes and origin of the ground frame of a plane (see the module docstring).

    Args:
        plane: (4,) or (..., 4) ground plane(s), camera frame (normalised here).

    Returns:
        ``(R, origin)``: ``R`` (..., 3, 3) with rows ``x_g, y_g, z_g`` (camera-frame unit
        vectors; ``R`` maps camera vectors to ground coordinates), ``origin`` (..., 3) the
        camera-frame position of the ground frame's origin ``-d n``.

    Raises:
        ValueError: wrong shape, NaN/inf, zero normal, normal parallel to camera x.
    """
    return _frame(_plane(plane))


def camera_to_ground_transform(plane) -> Array:
    """4x4 rigid transform(s) ``(..., 4, 4)`` mapping camera-frame points to the ground
    frame: ``[R | -R O]`` (see :func:`ground_frame`); its inverse is ``[R^T | O]``."""
    rot, origin = ground_frame(plane)
    t = -(rot @ origin[..., None])[..., 0]
    if _is_t(rot):
        out = torch.zeros(rot.shape[:-2] + (4, 4), dtype=rot.dtype, device=rot.device)
    else:
        out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def _points(points, name: str = 'points'):
    p = _to_array(points, name)
    if p.ndim == 0 or p.shape[-1] != 3:
        raise ValueError(f'{name}: expected (..., 3) points, got shape {tuple(p.shape)}')
    _check_finite(p, name)
    return p


def camera_to_ground_points(points, plane) -> Array:
    """Camera-frame points ``(..., 3)`` -> ground-frame points ``(..., 3)``
    (``R (p - O)``; ground z = height above the plane).  ``plane`` (4,) or broadcastable
    ``(..., 4)``."""
    p = _points(points)
    rot, origin = _frame(_plane(plane, p))
    return ((p - origin)[..., None, :] * rot).sum(-1)


def ground_to_camera_points(points, plane) -> Array:
    """Ground-frame points ``(..., 3)`` -> camera-frame points ``(..., 3)``
    (``R^T q + O``); inverse of :func:`camera_to_ground_points`."""
    q = _points(points)
    rot, origin = _frame(_plane(plane, q))
    return (q[..., :, None] * rot).sum(-2) + origin


# ------------------------------------------------------------------------- headings
def _headings(ry: Array) -> Array:
    zero = ry * 0
    return _stack([ry.cos() if _is_t(ry) else np.cos(ry), zero,
                   -(ry.sin() if _is_t(ry) else np.sin(ry))], -1)


def _in_plane_heading(ry: Array, n: Array, name: str = 'boxes') -> Array:
    """Unit projection of ``h(ry)`` onto the plane of normal ``n`` (both (N, ...))."""
    h = _headings(ry)
    g = h - _dot(h, n)[..., None] * n
    gn = _norm(g)
    if bool((gn <= 1e-6).any()):
        raise ValueError(f'{name}: a heading (cos ry, 0, -sin ry) is perpendicular to the '
                         'ground plane, its direction on the ground is undefined')
    return g / gn[..., None]


def ry_to_ground_yaw(ry, plane) -> Array:
    """Ground-frame yaw ``(N,)`` of camera rotations ``ry`` ``(N,)`` on ``plane``:
    ``yaw = atan2(y_g . h(ry), x_g . h(ry))`` (the heading projected onto the plane)."""
    r = _to_array(ry, 'ry')
    _check_finite(r, 'ry')
    pl = _plane(plane, r)
    rot, _ = _frame(pl)
    h = _headings(r)
    hx, hy = _dot(h, rot[..., 0, :]), _dot(h, rot[..., 1, :])
    if bool((hx * hx + hy * hy <= 1e-12).any()):
        raise ValueError('ry: a heading is perpendicular to the ground plane')
    return _wrap(torch.atan2(hy, hx) if _is_t(hx) else np.arctan2(hy, hx))


def ground_yaw_to_ry(yaw, plane) -> Array:
    """Camera rotation ``ry`` ``(N,)`` whose heading projects onto the plane with ground
    yaw ``yaw`` (exact inverse of :func:`ry_to_ground_yaw`): ``g = R^T (cos yaw, sin yaw,
    0)``, ``v = g - (g_y / b) n``, ``ry = atan2(-v_z, v_x)``."""
    y = _to_array(yaw, 'yaw')
    _check_finite(y, 'yaw')
    pl = _plane(plane, y)
    rot, _ = _frame(pl)
    n = pl[..., :3]
    small_b = (n[..., 1].abs() if _is_t(n) else np.abs(n[..., 1])) <= 1e-9
    if bool(small_b.any()):
        raise ValueError('plane: b = 0, camera headings (y = 0) do not determine a '
                         'direction on this plane')
    cy, sy = (y.cos(), y.sin()) if _is_t(y) else (np.cos(y), np.sin(y))
    g = cy[..., None] * rot[..., 0, :] + sy[..., None] * rot[..., 1, :]
    v = g - (g[..., 1] / n[..., 1])[..., None] * n
    return _wrap(torch.atan2(-v[..., 2], v[..., 0]) if _is_t(v)
                 else np.arctan2(-v[..., 2], v[..., 0]))


def ground_box_axes(boxes, plane) -> Tuple[Array, Array, Array]:
    """Camera-frame unit axes of the ground-aligned boxes: ``(e_l, e_down, e_w)``, each
    (N, 3): the heading on the plane, ``-n`` and ``e_l x e_down`` -- the roles of
    camera x, y, z for the yaw-only box (a proper rotation ``[e_l, e_down, e_w]``)."""
    b = _boxes(boxes)
    pl = _broadcast_plane(_plane(plane, b), b.shape[0])
    n = pl[..., :3]
    e_l = _in_plane_heading(b[:, 6], n)
    e_down = -n
    return e_l, e_down, _cross(e_l, e_down)


# --------------------------------------------------------------------------- corners
def ground_aligned_corners(boxes, plane) -> Array:
    """Corners ``(N, 8, 3)`` (camera frame) of camera boxes standing on the ground.

    Args:
        boxes: ``(N, 7)`` ``[x, y, z, l, h, w, ry]`` bottom-centre camera boxes (array,
            tensor or ``CameraInstance3DBoxes``).
        plane: ``(4,)`` or ``(N, 4)`` ground plane(s) ``(a, b, c, d)`` of the same camera.

    Returns:
        The corners of the upright box on the plane: bottom centre ``(x, y, z)``, up axis
        the plane's upward unit normal, heading ``(cos ry, 0, -sin ry)`` projected onto the
        plane (Rope3D devkit ``project_3d_ground``), in mmdet3d's corner order (corners
        2, 3, 6, 7 are the bottom face).  With ``plane = (0, -1, 0, d)`` this equals
        ``CameraInstance3DBoxes(boxes).corners``.  Numpy: float64; tensors keep dtype
        and device (a numpy plane is converted like ``boxes``).

    Raises:
        ValueError: wrong shapes, NaN/inf, a plane with a zero normal, a heading
        perpendicular to the plane.
    """
    b = _boxes(boxes)
    e_l, e_down, e_w = ground_box_axes(b, plane)
    unit = torch.as_tensor(_UNIT_CORNERS, dtype=b.dtype, device=b.device) if _is_t(b) \
        else _UNIT_CORNERS
    size = b[:, 3:6]  # l, h, w
    off = unit[None] * size[:, None, :]  # (N, 8, 3) in (l, h, w) box axes
    return (b[:, None, :3] + off[..., 0:1] * e_l[:, None] + off[..., 1:2] * e_down[:, None]
            + off[..., 2:3] * e_w[:, None])


# ----------------------------------------------------------------------------- boxes
def camera_to_ground_boxes(boxes, plane) -> Array:
    """Camera boxes ``(N, 7)`` ``[x, y, z, l, h, w, ry]`` -> ground boxes ``(N, 7)``
    ``[x, y, z, l, w, h, yaw]`` (module docstring): the bottom centre mapped by
    :func:`camera_to_ground_points`, sizes reordered, yaw of the heading projected onto
    the plane (:func:`ry_to_ground_yaw`).  ``plane`` (4,) or (N, 4)."""
    b = _boxes(boxes)
    pl = _broadcast_plane(_plane(plane, b), b.shape[0])
    rot, origin = _frame(pl)
    c = ((b[:, :3] - origin)[:, None, :] * rot).sum(-1)
    e_l = _in_plane_heading(b[:, 6], pl[:, :3])
    gx, gy = _dot(e_l, rot[:, 0]), _dot(e_l, rot[:, 1])
    yaw = _wrap(torch.atan2(gy, gx) if _is_t(gx) else np.arctan2(gy, gx))
    cat = torch.cat if _is_t(b) else np.concatenate
    return cat([c, b[:, 3:4], b[:, 5:6], b[:, 4:5], yaw[:, None]], 1)


def ground_to_camera_boxes(boxes, plane) -> Array:
    """Ground boxes ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` -> camera boxes ``(N, 7)``
    ``[x, y, z, l, h, w, ry]``; exact inverse of :func:`camera_to_ground_boxes`
    (``ry`` by :func:`ground_yaw_to_ry`, wrapped to [-pi, pi))."""
    g = _boxes(boxes)
    pl = _broadcast_plane(_plane(plane, g), g.shape[0])
    c = ground_to_camera_points(g[:, :3], pl)
    ry = ground_yaw_to_ry(g[:, 6], pl)
    cat = torch.cat if _is_t(g) else np.concatenate
    return cat([c, g[:, 3:4], g[:, 5:6], g[:, 4:5], ry[:, None]], 1)

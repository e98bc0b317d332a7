"""Camera-matrix helpers shared by the ground geometry and the pipeline transforms.

Frames and pixels follow ``docs/conventions.md``: camera frame x right, y down,
z forward (metres); continuous pixel coordinates with pixel ``(i, j)`` covering
``[i, i+1) x [j, j+1)``.  ``cam2img`` is the projection matrix ``P`` (4x4 after
:func:`as_cam2img`); a point ``p`` (camera frame) projects to
``(u, v) = (P[0] @ [p, 1], P[1] @ [p, 1]) / (P[2] @ [p, 1])``.

Functions accept numpy arrays; the ones marked *numpy/torch* also accept torch
tensors (no validation is done on tensors, to avoid host synchronisation).
"""
from typing import Tuple, Union

import numpy as np
import torch

Array = Union[np.ndarray, torch.Tensor]


def as_cam2img(cam2img, field: str = 'cam2img') -> np.ndarray:
    """Validate a projection matrix and return it as a 4x4 float64 array.

    Args:
        cam2img: 3x3 (K), 3x4 or 4x4 matrix (list, tuple, ndarray or tensor).
        field: name used in error messages (e.g. ``"results['cam2img']"``).

    Returns:
        np.ndarray: (4, 4) float64; a 3x3 K is placed top-left, the last row is
        ``[0, 0, 0, 1]`` when missing.

    Raises:
        ValueError: wrong shape, non-finite entries or a singular 3x3 part.
    """
    if isinstance(cam2img, torch.Tensor):
        cam2img = cam2img.detach().cpu().numpy()
    try:
        mat = np.asarray(cam2img, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f'{field}: cannot be read as a numeric matrix ({err})') from None
    if mat.shape not in ((3, 3), (3, 4), (4, 4)):
        raise ValueError(f'{field}: expected a 3x3, 3x4 or 4x4 matrix, got shape {mat.shape}')
    if not np.all(np.isfinite(mat)):
        raise ValueError(f'{field}: contains non-finite values: {mat.tolist()}')
    out = np.eye(4)
    out[:mat.shape[0], :mat.shape[1]] = mat
    m = out[:3, :3]
    if abs(np.linalg.det(m)) < 1e-12 * max(1.0, np.abs(m).max()) ** 3:
        raise ValueError(f'{field}: the 3x3 part is singular: {m.tolist()}')
    return out


def pad_cam2img(cam2img: Array) -> Array:
    """*numpy/torch* Pad (..., 3, 3) / (..., 3, 4) matrices to (..., 4, 4), no checks."""
    if not isinstance(cam2img, (np.ndarray, torch.Tensor)):
        cam2img = np.asarray(cam2img, dtype=np.float64)
    shape = tuple(cam2img.shape[-2:])
    if shape == (4, 4):
        return cam2img
    if shape not in ((3, 3), (3, 4)):
        raise ValueError(f'cam2img: expected (..., 3|4, 3|4), got {tuple(cam2img.shape)}')
    if isinstance(cam2img, torch.Tensor):
        out = torch.zeros(cam2img.shape[:-2] + (4, 4), dtype=cam2img.dtype,
                          device=cam2img.device)
    else:
        out = np.zeros(cam2img.shape[:-2] + (4, 4), dtype=np.result_type(cam2img, np.float32))
    out[..., :shape[0], :shape[1]] = cam2img
    out[..., 3, 3] = 1
    return out


def camera_center(cam2img: Array) -> Array:
    """*numpy/torch* Projection centre in the camera frame, (..., 3).

    ``P = [M | p4]`` projects ``p`` like ``M (p - C)`` with ``C = -M^-1 p4``; C is the
    origin for a plain ``K`` and e.g. the stereo baseline offset for KITTI's P2.
    """
    p = pad_cam2img(cam2img)
    m, p4 = p[..., :3, :3], p[..., :3, 3]
    if isinstance(p, torch.Tensor):
        return -torch.linalg.solve(m, p4.unsqueeze(-1)).squeeze(-1)
    return -np.linalg.solve(m, p4[..., None])[..., 0]


def project_points(points: Array, cam2img: Array) -> Tuple[Array, Array]:
    """*numpy/torch* Project camera-frame points to continuous pixel coordinates.

    Args:
        points: (..., 3) camera-frame points (m).
        cam2img: (3|4, 3|4) or broadcastable (..., 4, 4) projection matrix.

    Returns:
        (uv, w): uv (..., 2) pixels, w (...) the homogeneous depth
        ``P[2] @ [p, 1]`` (the z of ``p - C``); a point is in front of the camera iff
        ``w > 0`` (uv is meaningless otherwise).
    """
    p = pad_cam2img(cam2img)
    if isinstance(points, torch.Tensor):
        p = torch.as_tensor(p, dtype=points.dtype, device=points.device)
    m, p4 = p[..., :3, :3], p[..., :3, 3]
    x = (m @ points[..., :, None])[..., 0] + p4
    w = x[..., 2]
    if isinstance(x, torch.Tensor):
        return x[..., :2] / w[..., None], w
    with np.errstate(divide='ignore', invalid='ignore'):
        return x[..., :2] / w[..., None], w


def pixel_rays(uv: Array, cam2img: Array) -> Array:
    """*numpy/torch* Ray directions ``M^-1 [u, v, 1]`` (..., 3), not normalised, z-part 1
    for upper-triangular K.  The ray of pixel uv is ``C + t * r``, t > 0."""
    p = pad_cam2img(cam2img)
    if isinstance(uv, torch.Tensor):
        p = torch.as_tensor(p, dtype=uv.dtype, device=uv.device)
    m = p[..., :3, :3]
    if isinstance(uv, torch.Tensor):
        h = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)
        minv = torch.linalg.inv(m)
    else:
        h = np.concatenate([uv, np.ones_like(uv[..., :1])], -1)
        minv = np.linalg.inv(m)
    return (minv @ h[..., :, None])[..., 0]


def scale_cam2img(cam2img, scale_x: float, scale_y: float) -> np.ndarray:
    """Intrinsics after resizing the image by (scale_x, scale_y): rows 0 and 1 scaled.

    Exact for the continuous pixel convention (``cv2.resize``: u' = sx u).
    Returns a new (4, 4) float64 array.
    """
    p = as_cam2img(cam2img).copy()
    p[0] *= scale_x
    p[1] *= scale_y
    return p


def flip_cam2img(cam2img, width: float) -> np.ndarray:
    """Projection matrix of the horizontally flipped image of width ``width``.

    The flipped image shows the mirrored scene (camera-frame ``x -> -x``) with
    ``u -> width - u``, so ``P' = F P D`` with ``F = [[-1, 0, W], [0, 1, 0], [0, 0, 1]]``
    (image) and ``D = diag(-1, 1, 1, 1)`` (scene).  Entry-wise: ``cx -> W - cx``,
    ``P[0, 3] -> W * P[2, 3] - P[0, 3]`` (i.e. ``-P[0, 3]`` when ``P[2, 3] = 0``),
    skew ``P[0, 1] -> -P[0, 1]``; fx, fy, cy and row 1 are unchanged.
    Returns a new (4, 4) float64 array.
    """
    p = as_cam2img(cam2img)
    f = np.eye(4)
    f[0, 0], f[0, 2] = -1.0, float(width)
    d = np.diag([-1.0, 1.0, 1.0, 1.0])
    return f @ p @ d


def shift_cam2img(cam2img, dx: float, dy: float) -> np.ndarray:
    """Projection matrix of the image translated by ``(dx, dy)`` pixels
    (``u -> u + dx``, ``v -> v + dy``): ``P' = T P`` with ``T = [[1, 0, dx], [0, 1, dy],
    [0, 0, 1]]``, i.e. rows 0 / 1 gain ``dx`` / ``dy`` times row 2 (cx, cy move, and so
    do ``P[0, 3]`` / ``P[1, 3]`` when ``P[2, 3] != 0``).  Returns a new (4, 4) float64."""
    p = as_cam2img(cam2img).copy()
    p[0] += dx * p[2]
    p[1] += dy * p[2]
    return p


def to_opencv_pixels(h_cont: np.ndarray) -> np.ndarray:
    """Convert a 3x3 homography between continuous pixel coordinates (pixel centre
    at ``i + 0.5``) to OpenCV's integer-centre convention (pixel centre at ``i``),
    as needed by ``cv2.warpPerspective``: ``S H S^-1`` with ``S = translate(-0.5)``."""
    s = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    s_inv = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    return s @ np.asarray(h_cont, dtype=np.float64) @ s_inv


def apply_homography(h: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Map (..., 2) pixel coordinates through a 3x3 homography (same convention)."""
    uv = np.asarray(uv, dtype=np.float64)
    x = uv @ h[:2, :2].T + h[:2, 2]
    w = uv @ h[2, :2] + h[2, 2]
    return x / w[..., None]


def rotation_homography(cam2img, rotation: np.ndarray) -> np.ndarray:
    """Homography ``M R M^-1`` (continuous pixels) of a camera rotated by ``rotation``
    about its projection centre: a point ``p`` seen at ``u`` by the old camera is seen at
    ``H u`` by the new one, whose frame maps ``p -> R (p - C) + C`` (same ``cam2img``)."""
    p = as_cam2img(cam2img)
    m = p[:3, :3]
    return m @ np.asarray(rotation, dtype=np.float64) @ np.linalg.inv(m)

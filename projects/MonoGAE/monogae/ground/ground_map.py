"""Ground representations on a stride grid of the network input.

Grid (``docs/conventions.md``): for an input of ``H x W`` pixels and stride ``s`` the
grid has ``Hg = ceil(H / s)`` rows and ``Wg = ceil(W / s)`` columns; cell ``(r, c)``
is sampled at its centre pixel ``((c + 0.5) s, (r + 0.5) s)`` (continuous pixels).

Three representations (the paper's ground depth / global and refined ground plane
equation maps):

* :func:`ground_depth_map` — camera-frame depth z of the ray-plane intersection at
  each cell centre, ``fill_value`` (default 0) and mask False where the ray misses the
  ground (at or above the horizon) or the intersection lies beyond ``max_depth``.
* :func:`equation_map` — the global plane G (normalised) in every cell.
* :func:`refined_ground_map` — G, overwritten inside image triangles whose vertices
  are the projected bottom centres of the annotated boxes by the plane through the
  three 3D bottom centres.  The projected points are triangulated with
  ``scipy.spatial.Delaunay``; implausible triangles are rejected and counted (see
  :func:`ground_triangles`); the accepted ones are rasterised at grid resolution:

  - ``rasterizer='exact'`` (default): exact point location of the cell centres in the
    same triangulation (``Delaunay.find_simplex``).  A cell carries a triangle's plane
    iff its centre lies in the triangle; Delaunay triangles do not overlap, and the
    result is mirror-symmetric (a horizontally flipped frame gives the flipped map).
  - ``rasterizer='opencv'``: ``cv2.fillConvexPoly`` per triangle, large triangles
    first so small ones win on shared boundary cells.  OpenCV rounds edges to the
    nearest cell centre and is not mirror-symmetric: cells whose centre lies within
    about 0.7 cell of a triangle edge may carry the neighbouring (smaller) triangle's
    plane, a refined plane just outside the hull, or (rarely, at sharp vertices) G,
    and may differ between a frame and its flip; cells more than about half a cell
    inside a triangle always carry that triangle's plane.
"""
import math
from typing import Dict, Optional, Sequence, Tuple

import cv2
import numpy as np
from scipy.spatial import Delaunay, QhullError

from ..threads import single_thread_blas
from .camera import as_cam2img, project_points
from .plane import backproject_to_plane, normalize_plane

#: rejection codes used in ``ground_triangles(...)['reason']``
ACCEPTED, REJECT_COLLINEAR, REJECT_NORMAL_ANGLE, REJECT_CAMERA_BELOW = 0, 1, 2, 3

_FIX_SHIFT = 8  # fixed-point bits of the vertices passed to OpenCV


def _check_hw(img_hw, field: str = 'img_hw') -> Tuple[int, int]:
    try:
        h, w = (int(x) for x in tuple(img_hw)[:2])
    except (TypeError, ValueError):
        raise ValueError(f'{field}: expected (H, W), got {img_hw!r}') from None
    if h <= 0 or w <= 0:
        raise ValueError(f'{field}: image size must be positive, got {(h, w)}')
    return h, w


def grid_shape(img_hw: Sequence[int], stride: int = 16) -> Tuple[int, int]:
    """Grid size ``(ceil(H / s), ceil(W / s))`` for an ``(H, W)`` input."""
    h, w = _check_hw(img_hw)
    if int(stride) != stride or stride <= 0:
        raise ValueError(f'stride: must be a positive integer, got {stride!r}')
    return math.ceil(h / stride), math.ceil(w / stride)


def grid_centers(img_hw: Sequence[int], stride: int = 16) -> np.ndarray:
    """Cell-centre pixels, (Hg, Wg, 2) float64 ``(u, v) = ((c + 0.5) s, (r + 0.5) s)``."""
    hg, wg = grid_shape(img_hw, stride)
    u = (np.arange(wg) + 0.5) * stride
    v = (np.arange(hg) + 0.5) * stride
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], -1)


def ground_depth_map(cam2img, plane, img_hw: Sequence[int], stride: int = 16,
                     max_depth: Optional[float] = 200.0, min_depth: float = 1e-3,
                     fill_value: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Ground depth at the cell centres.

    Args:
        cam2img: projection matrix of the network input (3x3, 3x4 or 4x4).
        plane: (4,) ground plane G.
        img_hw: network input size (H, W) in pixels.
        stride: grid stride in pixels.
        max_depth: intersections farther than this (m) are invalid; None: no limit.
        min_depth: intersections with z <= min_depth are invalid.
        fill_value: depth written to invalid cells.

    Returns:
        (depth, mask): (Hg, Wg) float32 camera-frame z (m), (Hg, Wg) bool valid.
    """
    cam = as_cam2img(cam2img)
    g = normalize_plane(plane)
    _, depth, valid = backproject_to_plane(grid_centers(img_hw, stride), cam, g,
                                           min_depth=min_depth, max_depth=max_depth,
                                           fill_value=fill_value)
    return depth.astype(np.float32), valid


def equation_map(plane, img_hw: Sequence[int], stride: int = 16) -> Tuple[np.ndarray, np.ndarray]:
    """Global ground-plane equation map: (Hg, Wg, 4) float32 copies of the normalised G,
    and an all-True (Hg, Wg) mask."""
    g = normalize_plane(plane)
    hg, wg = grid_shape(img_hw, stride)
    return (np.broadcast_to(g.astype(np.float32), (hg, wg, 4)).copy(),
            np.ones((hg, wg), dtype=bool))


def _empty_stats(num: int) -> Dict:
    return dict(num_points=num, non_finite=0, behind_camera=0, out_of_bounds=0,
                usable_points=0, duplicate_points=0, triangles=0, rejected_collinear=0,
                rejected_normal_angle=0, rejected_camera_below=0, accepted_triangles=0,
                refined_cells=0, fallback='')


@single_thread_blas()  # tiny LAPACK solves: see monogae.threads
def ground_triangles(cam2img, plane, bottom_centers, img_hw: Optional[Sequence[int]] = None,
                     max_normal_angle: float = 15.0, collinear_tol: float = 0.01,
                     min_depth: float = 0.1, bounds_margin: float = 1.0) -> Dict:
    """Delaunay triangles of the projected bottom centres, their planes and verdicts.

    Points are dropped (and counted) when non-finite, behind the camera (homogeneous
    depth ``w <= min_depth``) or, if ``img_hw`` is given, projected more than
    ``bounds_margin`` image sizes outside the image.  A triangle is rejected (first
    matching reason counts) when

    1. near-collinear in 3D: ``2 * area / longest_edge^2 < collinear_tol`` (the
       triangle's height over its longest edge, relative to that edge);
    2. its normal is more than ``max_normal_angle`` degrees from G's normal;
    3. the camera is not above its plane (``d <= 0`` once oriented like G).

    Args:
        cam2img: projection matrix (3x3, 3x4 or 4x4).
        plane: (4,) global ground plane G.
        bottom_centers: (N, 3) camera-frame bottom centres (N may be 0).
        img_hw: optional image size for the bounds check.
        max_normal_angle: degrees.
        collinear_tol: see 1.
        min_depth: metres.
        bounds_margin: in image sizes.

    Returns:
        dict with ``points`` (M, 3) and ``uv`` (M, 2) of the usable points,
        ``simplices`` (T, 3) int indices into them, ``planes`` (T, 4) (oriented like
        G; NaN for degenerate ones), ``reason`` (T,) int codes (``ACCEPTED``,
        ``REJECT_COLLINEAR``, ``REJECT_NORMAL_ANGLE``, ``REJECT_CAMERA_BELOW``),
        ``accepted`` (T,) bool, ``area_px`` (T,) image-space areas, ``delaunay``
        (the ``scipy.spatial.Delaunay`` object or None), ``plane`` (normalised G) and
        ``stats`` (counts, ``fallback`` = '' or 'too_few_points' /
        'degenerate_triangulation' when no triangulation exists).
    """
    cam = as_cam2img(cam2img)
    g = normalize_plane(plane)
    try:
        pts = np.asarray(bottom_centers, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f'bottom_centers: cannot be read as an (N, 3) array ({err})') from None
    if pts.size == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f'bottom_centers: expected shape (N, 3), got {pts.shape}')
    stats = _empty_stats(len(pts))
    finite = np.isfinite(pts).all(1)
    stats['non_finite'] = int((~finite).sum())
    pts = pts[finite]
    uv, w = project_points(pts, cam)
    front = w > min_depth
    stats['behind_camera'] = int((~front).sum())
    pts, uv = pts[front], uv[front]
    if img_hw is not None and len(pts):
        h, w_img = _check_hw(img_hw)
        lo = -bounds_margin * np.array([w_img, h])
        hi = (1 + bounds_margin) * np.array([w_img, h])
        inside = np.all((uv >= lo) & (uv <= hi), 1)
        stats['out_of_bounds'] = int((~inside).sum())
        pts, uv = pts[inside], uv[inside]
    stats['usable_points'] = len(pts)
    out = dict(points=pts, uv=uv, simplices=np.zeros((0, 3), np.int64),
               planes=np.zeros((0, 4)), reason=np.zeros(0, np.int64),
               accepted=np.zeros(0, bool), area_px=np.zeros(0), delaunay=None, plane=g,
               stats=stats)
    if len(pts) < 3:
        stats['fallback'] = 'too_few_points'
        return out
    try:
        tri = Delaunay(uv)
    except QhullError:
        stats['fallback'] = 'degenerate_triangulation'
        return out
    simp = tri.simplices.astype(np.int64)
    stats['duplicate_points'] = int(len(np.unique(tri.coplanar[:, 0]))) if len(tri.coplanar) else 0
    # planes through the triangles (Eq. 6), written out for speed (~100 triangles)
    p1, p2, p3 = pts[simp[:, 0]], pts[simp[:, 1]], pts[simp[:, 2]]
    e1, e2, e3 = p2 - p1, p3 - p1, p3 - p2
    n = np.stack([e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1],
                  e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2],
                  e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]], 1)
    n_len = np.sqrt((n * n).sum(1))
    l1, l2, l3 = (e1 * e1).sum(1), (e2 * e2).sum(1), (e3 * e3).sum(1)
    ok = n_len > 1e-9 * np.sqrt(l1 * l2)
    longest2 = np.maximum(np.maximum(l1, l2), l3)
    shape_q = n_len / np.where(ok, longest2, 1.0)  # 2 * area / longest_edge^2
    n = n / np.where(ok, n_len, 1.0)[:, None]
    cos_angle = n @ g[:3]
    flip = cos_angle < 0
    n[flip] *= -1.0
    cos_angle = np.abs(cos_angle)
    d = -(n * p1).sum(1)
    planes = np.concatenate([n, d[:, None]], 1)
    planes[~ok] = np.nan
    collinear = ~ok | (shape_q < collinear_tol)
    steep = cos_angle < math.cos(math.radians(max_normal_angle))
    below = ~(d > 0)
    reason = np.where(collinear, REJECT_COLLINEAR,
                      np.where(steep, REJECT_NORMAL_ANGLE,
                               np.where(below, REJECT_CAMERA_BELOW, ACCEPTED)))
    q1, q2, q3 = uv[simp[:, 0]], uv[simp[:, 1]], uv[simp[:, 2]]
    area = 0.5 * np.abs((q2[:, 0] - q1[:, 0]) * (q3[:, 1] - q1[:, 1])
                        - (q2[:, 1] - q1[:, 1]) * (q3[:, 0] - q1[:, 0]))
    stats['triangles'] = len(simp)
    stats['rejected_collinear'] = int((reason == REJECT_COLLINEAR).sum())
    stats['rejected_normal_angle'] = int((reason == REJECT_NORMAL_ANGLE).sum())
    stats['rejected_camera_below'] = int((reason == REJECT_CAMERA_BELOW).sum())
    stats['accepted_triangles'] = int((reason == ACCEPTED).sum())
    out.update(simplices=simp, planes=planes, reason=reason, accepted=reason == ACCEPTED,
               area_px=area, delaunay=tri)
    return out


def rasterize_triangles(uv_tri: np.ndarray, img_hw: Sequence[int], stride: int = 16,
                        order: Optional[np.ndarray] = None) -> np.ndarray:
    """Label grid of image triangles with ``cv2.fillConvexPoly`` (conservative).

    Args:
        uv_tri: (T, 3, 2) triangle vertices in continuous input pixels.
        img_hw: input size (H, W).
        stride: grid stride.
        order: drawing order (indices into T); later triangles overwrite earlier ones.
            Default: decreasing image area, so small triangles win.

    Returns:
        (Hg, Wg) int32 labels: triangle index + 1, 0 where no triangle was drawn.
    """
    hg, wg = grid_shape(img_hw, stride)
    labels = np.zeros((hg, wg), dtype=np.int32)
    if len(uv_tri) == 0:
        return labels
    uv_tri = np.asarray(uv_tri, dtype=np.float64)
    if order is None:
        e1, e2 = uv_tri[:, 1] - uv_tri[:, 0], uv_tri[:, 2] - uv_tri[:, 0]
        area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        order = np.argsort(-area, kind='stable')
    # grid coordinates: OpenCV pixel (c, r) is the point (c, r) = centre of cell (r, c)
    fixed = np.round((uv_tri / stride - 0.5) * (1 << _FIX_SHIFT)).astype(np.int32)
    for k in order:
        cv2.fillConvexPoly(labels, fixed[k], int(k) + 1, cv2.LINE_8, _FIX_SHIFT)
    return labels


@single_thread_blas()  # the point location solves a 2x2 system per triangle
def refined_ground_map(cam2img, plane, bottom_centers, img_hw: Sequence[int], stride: int = 16,
                       max_normal_angle: float = 15.0, collinear_tol: float = 0.01,
                       min_depth: float = 0.1, bounds_margin: float = 1.0,
                       rasterizer: str = 'exact', mask_global: bool = False
                       ) -> Tuple[np.ndarray, np.ndarray, Dict]:
    """Refined ground-plane equation map (see the module docstring).

    Args:
        cam2img: projection matrix of the network input.
        plane: (4,) global ground plane G.
        bottom_centers: (N, 3) camera-frame bottom centres of the annotated boxes.
        img_hw: network input size (H, W).
        stride: grid stride.
        max_normal_angle, collinear_tol, min_depth, bounds_margin: see
            :func:`ground_triangles`.
        rasterizer: ``'exact'`` (cell centre in triangle) or ``'opencv'``
            (conservative ``cv2.fillConvexPoly``), see the module docstring.
        mask_global: the mask marks only the refined cells (inside an accepted
            triangle); the cells that keep G are masked out.

    Returns:
        (map, mask, stats): (Hg, Wg, 4) float32 planes (unit normal, oriented like
        G), (Hg, Wg) bool: all True (every cell has a plane target), or with
        ``mask_global`` True in the refined cells only, and the stats dict
        of :func:`ground_triangles` with ``refined_cells`` filled in.  Frames with
        fewer than three usable points (or no valid triangle) give the equation map.
    """
    if rasterizer not in ('opencv', 'exact'):
        raise ValueError(f"rasterizer: must be 'opencv' or 'exact', got {rasterizer!r}")
    tris = ground_triangles(cam2img, plane, bottom_centers, img_hw=img_hw,
                            max_normal_angle=max_normal_angle, collinear_tol=collinear_tol,
                            min_depth=min_depth, bounds_margin=bounds_margin)
    stats = tris['stats']
    g = tris['plane']
    hg, wg = grid_shape(img_hw, stride)
    acc = np.flatnonzero(tris['accepted'])
    table = np.concatenate([g[None], tris['planes']], 0).astype(np.float32)
    if len(acc) == 0:
        labels = np.zeros((hg, wg), np.int64)
    elif rasterizer == 'opencv':
        uv_tri = tris['uv'][tris['simplices'][acc]]
        order = np.argsort(-tris['area_px'][acc], kind='stable')
        lab = rasterize_triangles(uv_tri, img_hw, stride, order=order)
        # local label k+1 -> global triangle acc[k]+1
        lut = np.concatenate([[0], acc + 1])
        labels = lut[lab]
    else:
        simplex = tris['delaunay'].find_simplex(grid_centers(img_hw, stride).reshape(-1, 2))
        simplex = simplex.reshape(hg, wg)
        labels = np.where(simplex >= 0, simplex + 1, 0)
        labels = np.where(tris['accepted'][np.maximum(simplex, 0)] & (simplex >= 0), labels, 0)
    stats['refined_cells'] = int((labels > 0).sum())
    mask = labels > 0 if mask_global else np.ones((hg, wg), dtype=bool)
    return table[labels], mask, stats

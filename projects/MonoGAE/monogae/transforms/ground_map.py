"""``GenerateGroundPlaneMap``: ground-map targets for a sample."""
import hashlib
import logging
from collections import Counter, OrderedDict

import numpy as np
from mmcv.transforms import BaseTransform
from mmdet3d.registry import TRANSFORMS
from mmdet3d.structures import CameraInstance3DBoxes
from mmengine.logging import print_log

from ..ground.camera_prior import camera_ground_map
from ..ground.ground_map import equation_map, ground_depth_map, refined_ground_map
from .common import field_name, get_cam2img, get_plane, input_hw, to_numpy

_COUNT_KEYS = ('non_finite', 'behind_camera', 'out_of_bounds', 'duplicate_points',
               'rejected_collinear', 'rejected_normal_angle', 'rejected_camera_below')


@TRANSFORMS.register_module()
class GenerateGroundPlaneMap(BaseTransform):
    """Ground depth / global / refined ground-plane-equation map of the network input.

    Required keys: ``denorm`` ((4,) plane G), ``cam2img`` (3x3, 3x4 or 4x4, list or
    array), ``pad_shape`` or ``img_shape`` (or ``img``).
    Optional: ``gt_bboxes_3d`` (:class:`CameraInstance3DBoxes`, camera frame,
    bottom-centre origin; absent or empty at test time: the refined map is G).

    Added keys:

    * ``gt_ground_map``: float32 (Hg, Wg, 4) for ``'equation'``/``'refined'`` (unit
      normal, ``b < 0``), (Hg, Wg, 1) camera-frame depth (m) for ``'depth'``.
    * ``gt_ground_mask``: bool (Hg, Wg); all True for the equation modes (with
      ``refined_cells_only``: True only inside the objects' triangles), False where
      the ray misses the ground or is beyond ``max_depth`` for ``'depth'``.
    * ``ground_map_stats``: dict of counts of the refined mode (dropped points and
      rejected triangles, see :func:`monogae.ground.ground_triangles`); running totals
      are kept in ``self.totals`` and frames with drops/rejections are logged at DEBUG.

    Args:
        mode: ``'refined'``, ``'equation'`` or ``'depth'``.
        stride: grid stride in input pixels (``Hg = ceil(H / stride)``).
        max_depth: depth mode: farther ground is invalid (m).
        depth_fill: depth mode: value of invalid cells.
        max_normal_angle: refined mode: max angle (deg) between a triangle's normal and G.
        collinear_tol: refined mode: min ``2 * area / longest_edge^2`` of a triangle.
        min_depth: refined mode: bottom centres with depth <= this are behind the camera.
        rasterizer: refined mode: ``'exact'`` (a cell takes a triangle's plane iff its
            centre lies in it; flip-symmetric) or ``'opencv'`` (conservative
            ``cv2.fillConvexPoly``), see :mod:`monogae.ground.ground_map`.
        refined_cells_only: refined mode: supervise only the cells inside the
            objects' triangles (the local ground measured by the annotations); the
            cells that keep the global plane G are masked out of the loss.  With the
            full map the L1 optimum of a fixed camera's cell is the median over frames,
            which is G in most cells (the triangles cover a cell in a minority of
            frames), so the predicted map stays at the calibrated plane; masked, it is
            the median of the measured local planes (docs/learning.md).
    """

    MODES = ('refined', 'equation', 'depth')

    def __init__(self, mode: str = 'refined', stride: int = 16, max_depth: float = 200.0,
                 depth_fill: float = 0.0, max_normal_angle: float = 15.0,
                 collinear_tol: float = 0.01, min_depth: float = 0.1,
                 rasterizer: str = 'exact', refined_cells_only: bool = False) -> None:
        if mode not in self.MODES:
            raise ValueError(f'mode: must be one of {self.MODES}, got {mode!r}')
        if int(stride) != stride or stride <= 0:
            raise ValueError(f'stride: must be a positive integer, got {stride!r}')
        if rasterizer not in ('opencv', 'exact'):
            raise ValueError(f"rasterizer: must be 'opencv' or 'exact', got {rasterizer!r}")
        if not max_depth > 0:
            raise ValueError(f'max_depth: must be > 0, got {max_depth}')
        self.mode = mode
        self.stride = int(stride)
        self.max_depth = float(max_depth)
        self.depth_fill = float(depth_fill)
        self.max_normal_angle = float(max_normal_angle)
        self.collinear_tol = float(collinear_tol)
        self.min_depth = float(min_depth)
        self.rasterizer = rasterizer
        self.refined_cells_only = bool(refined_cells_only)
        if self.refined_cells_only and mode != 'refined':
            raise ValueError(f"refined_cells_only needs mode='refined', got {mode!r}")
        self.totals = Counter()

    def _bottom_centers(self, results: dict) -> np.ndarray:
        boxes = results.get('gt_bboxes_3d')
        if boxes is None:
            return np.zeros((0, 3))
        if isinstance(boxes, CameraInstance3DBoxes):
            return to_numpy(boxes.bottom_center).astype(np.float64).reshape(-1, 3)
        if isinstance(boxes, np.ndarray) and boxes.size == 0:
            return np.zeros((0, 3))
        raise TypeError(f"{field_name(results, 'gt_bboxes_3d')}: expected "
                        f'CameraInstance3DBoxes (camera frame), got {type(boxes).__name__}')

    def transform(self, results: dict) -> dict:
        plane = get_plane(results)
        cam = get_cam2img(results)
        hw = input_hw(results)
        if self.mode == 'equation':
            gmap, mask = equation_map(plane, hw, self.stride)
            stats = {}
        elif self.mode == 'depth':
            depth, mask = ground_depth_map(cam, plane, hw, self.stride, max_depth=self.max_depth,
                                           fill_value=self.depth_fill)
            gmap, stats = depth[..., None], {}
        else:
            gmap, mask, stats = refined_ground_map(
                cam, plane, self._bottom_centers(results), hw, self.stride,
                max_normal_angle=self.max_normal_angle, collinear_tol=self.collinear_tol,
                min_depth=self.min_depth, rasterizer=self.rasterizer,
                mask_global=self.refined_cells_only)
            self.totals['frames'] += 1
            for key in _COUNT_KEYS + ('num_points', 'triangles', 'accepted_triangles'):
                self.totals[key] += stats[key]
            if stats['fallback']:
                self.totals['fallback_' + stats['fallback']] += 1
            dropped = {k: stats[k] for k in _COUNT_KEYS if stats[k]}
            if dropped:
                print_log(f'GenerateGroundPlaneMap ({field_name(results, "gt_bboxes_3d")}): '
                          f'skipped {dropped}', logger='current', level=logging.DEBUG)
        results['gt_ground_map'] = np.ascontiguousarray(gmap, dtype=np.float32)
        results['gt_ground_mask'] = np.ascontiguousarray(mask, dtype=bool)
        results['ground_map_stats'] = stats
        return results

    def __repr__(self) -> str:
        return (f'{self.__class__.__name__}(mode={self.mode!r}, stride={self.stride}, '
                f'max_depth={self.max_depth}, depth_fill={self.depth_fill}, '
                f'max_normal_angle={self.max_normal_angle}, collinear_tol={self.collinear_tol}, '
                f'min_depth={self.min_depth}, rasterizer={self.rasterizer!r}, '
                f'refined_cells_only={self.refined_cells_only})')


@TRANSFORMS.register_module()
class GenerateCameraGroundPrior(BaseTransform):
    """The camera ground map of the network input: the prior of the plane map.

    Required keys: ``denorm``, ``cam2img`` and the input size (as
    :class:`GenerateGroundPlaneMap`), after every geometric augmentation; and
    ``ground_points`` ((N, 3) camera-frame ground points of the frame's camera, put
    there by the dataset's ``camera_ground_points`` option and moved by the
    augmentations; see :mod:`monogae.ground.camera_prior`).  Without ``ground_points``
    (a dataset without that option) the transform raises; with none (a camera the file
    does not hold) the prior is the calibrated plane.

    Added key: ``ground_prior_map`` float32 (Hg, Wg, 4) (packed as
    ``data_sample.ground_prior_map`` (4, Hg, Wg); ``MonoGAE(ground_prior='camera_map')``
    predicts the plane map as a residual on it).  ``self.totals`` counts the frames and
    those whose prior stayed the calibrated plane.

    Args:
        stride: grid stride in input pixels (the ground module's, as the targets').
        max_normal_angle, collinear_tol, min_depth: triangle checks of
            :func:`monogae.ground.refined_ground_map`.
        cache_size: maps kept per worker (least recently used out), keyed by their
            inputs (intrinsics, plane, points, input size): the frames of one camera
            share one map at test time, and a training frame without camera
            perturbation has one per flip state; 0 turns the cache off.  (One map's
            triangulation of a camera's ~1000 points costs about 20 ms.)
    """

    def __init__(self, stride: int = 16, max_normal_angle: float = 15.0,
                 collinear_tol: float = 0.01, min_depth: float = 0.1,
                 cache_size: int = 1024) -> None:
        if int(stride) != stride or stride <= 0:
            raise ValueError(f'stride: must be a positive integer, got {stride!r}')
        self.stride = int(stride)
        self.max_normal_angle = float(max_normal_angle)
        self.collinear_tol = float(collinear_tol)
        self.min_depth = float(min_depth)
        self.cache_size = int(cache_size)
        self._cache = OrderedDict()
        self.totals = Counter()

    def _map(self, cam2img: np.ndarray, plane: np.ndarray, pts: np.ndarray, hw):
        key = None
        if self.cache_size > 0:
            h = hashlib.blake2b(digest_size=16)
            for a in (cam2img, plane, pts, np.asarray(hw, np.int64)):
                a = np.ascontiguousarray(a)
                h.update(str(a.shape).encode())
                h.update(a.tobytes())
            key = h.digest()
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                self.totals['cache_hits'] += 1
                return hit[0].copy(), hit[1]
        gmap, refined = camera_ground_map(
            cam2img, plane, pts, hw, self.stride, max_normal_angle=self.max_normal_angle,
            collinear_tol=self.collinear_tol, min_depth=self.min_depth)
        gmap = np.ascontiguousarray(gmap, dtype=np.float32)
        if key is not None:
            self._cache[key] = (gmap.copy(), bool(refined.any()))
            if len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return gmap, bool(refined.any())

    def transform(self, results: dict) -> dict:
        if 'ground_points' not in results:
            raise KeyError(f"{field_name(results, 'ground_points')} is missing: "
                           'GenerateCameraGroundPrior needs the dataset option '
                           'camera_ground_points (the file tools/create_data.py writes)')
        pts = np.asarray(results['ground_points'], np.float64).reshape(-1, 3)
        gmap, refined = self._map(np.asarray(get_cam2img(results), np.float64),
                                  np.asarray(get_plane(results), np.float64), pts,
                                  tuple(int(v) for v in input_hw(results)))
        self.totals['frames'] += 1
        if not refined:
            self.totals['calibrated_plane_only'] += 1
        results['ground_prior_map'] = gmap
        return results

    def __repr__(self) -> str:
        return (f'{self.__class__.__name__}(stride={self.stride}, '
                f'max_normal_angle={self.max_normal_angle}, '
                f'collinear_tol={self.collinear_tol}, min_depth={self.min_depth}, '
                f'cache_size={self.cache_size})')

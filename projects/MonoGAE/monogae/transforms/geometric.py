"""Geometric augmentations that keep image, intrinsics, ground plane and labels consistent.

All transforms store ``cam2img`` as a 4x4 float64 array and record
``ori_cam2img`` (the matrix of the original image) before changing it.
"""
import hashlib
import logging
from typing import Optional, Tuple

import cv2
import numpy as np
import torch
from mmcv.transforms import BaseTransform
from mmdet3d.datasets.transforms import RandomFlip3D, Resize3D
from mmdet3d.registry import TRANSFORMS
from mmdet3d.structures import CameraInstance3DBoxes
from mmengine.logging import print_log

from ..ground.camera import (apply_homography, camera_center, flip_cam2img, project_points,
                             rotation_homography, shift_cam2img, to_opencv_pixels)
from ..ground.plane import level_to_camera_rotation, plane_to_pose, transform_plane
from .common import field_name, get_cam2img, get_plane, record_ori_cam2img, set_cam2img, to_numpy

_INTERP = dict(nearest=cv2.INTER_NEAREST, bilinear=cv2.INTER_LINEAR, bicubic=cv2.INTER_CUBIC)


def _wrap_angle(x):
    """Wrap angles to [-pi, pi)."""
    return (x + np.pi) % (2 * np.pi) - np.pi


@TRANSFORMS.register_module()
class ResizeMono3D(Resize3D):
    """Resize the image, 2D boxes, ``centers_2d`` and ``cam2img``.

    mmdet3d's ``Resize3D`` already scales rows 0 and 1 of ``cam2img`` by the actual
    (w, h) scale factors and ``centers_2d`` by the same factors, which is exact for the
    continuous pixel convention of ``cv2.resize`` (u' = sx u); this subclass adds
    input normalisation (cam2img of any accepted shape/type -> 4x4 float64),
    ``ori_cam2img`` recording and resets a stale ``pad_shape`` to the new
    ``img_shape``.  ``scale_factor`` = (w_scale, h_scale) is stored by the parent.
    ``gt_bboxes_3d``, ``depths`` and ``denorm`` are metric and unchanged.

    Args:
        scale: target (W, H).
        keep_ratio: keep the aspect ratio (then the image fits into ``scale``).
        **kwargs: other ``mmdet.datasets.transforms.Resize`` arguments.
    """

    def __init__(self, scale=None, keep_ratio: bool = False, **kwargs) -> None:
        super().__init__(scale=scale, keep_ratio=keep_ratio, **kwargs)

    def transform(self, results: dict) -> dict:
        record_ori_cam2img(results)
        had_pad = results.get('pad_shape') is not None
        results = super().transform(results)
        if had_pad:
            results['pad_shape'] = tuple(results['img_shape'][:2])
        return results


@TRANSFORMS.register_module()
class RandomFlipMono3D(RandomFlip3D):
    """Horizontal flip of a monocular sample.

    Flips (for an image of width W) the image and 2D boxes (mmdet), ``centers_2d``
    (u -> W - u), ``gt_bboxes_3d`` (x -> -x, yaw -> pi - yaw wrapped to [-pi, pi)),
    ``cam2img`` (``P' = F P D``, see :func:`monogae.ground.flip_cam2img`:
    cx -> W - cx, ``P[0, 3] -> W P[2, 3] - P[0, 3]``), ``denorm`` (a -> -a) and the
    camera's ``ground_points`` (x -> -x).
    mmdet3d's ``RandomFlip3D`` only updates cx, and only when ``centers_2d`` exists;
    this subclass fixes both and also works without 3D annotations (test time).
    Sets ``flip`` and ``flip_direction`` ('horizontal' or None).  A preset
    ``results['flip']`` is honoured (as in mmdet3d).

    Args:
        flip_ratio: probability of flipping (0 allowed).
    """

    def __init__(self, flip_ratio: float = 0.5, **kwargs) -> None:
        super().__init__(sync_2d=True, flip_ratio_bev_horizontal=flip_ratio,
                         flip_ratio_bev_vertical=0.0, **kwargs)

    def transform(self, input_dict: dict) -> dict:
        if 'img' not in input_dict:
            raise KeyError(f"{field_name(input_dict, 'img')} is missing: RandomFlipMono3D "
                           'flips an image')
        record_ori_cam2img(input_dict)
        return super().transform(input_dict)

    def random_flip_data_3d(self, input_dict: dict, direction: str = 'horizontal') -> None:
        if direction != 'horizontal':
            raise ValueError(f'RandomFlipMono3D: only horizontal flips are supported, '
                             f'got {direction!r}')
        width = input_dict['img'].shape[1]
        boxes = input_dict.get('gt_bboxes_3d')
        if boxes is not None and len(boxes):
            boxes.flip('horizontal')
            boxes.tensor[:, 6] = _wrap_angle(boxes.tensor[:, 6])
        if input_dict.get('centers_2d') is not None:
            input_dict['centers_2d'][..., 0] = width - input_dict['centers_2d'][..., 0]
        set_cam2img(input_dict, flip_cam2img(input_dict['cam2img'], width))
        if input_dict.get('denorm') is not None:
            plane = get_plane(input_dict).copy()
            plane[0] = -plane[0]
            input_dict['denorm'] = plane.astype(np.float32)
        if input_dict.get('ground_points') is not None:
            pts = np.array(input_dict['ground_points'], dtype=np.float32).reshape(-1, 3)
            pts[:, 0] = -pts[:, 0]
            input_dict['ground_points'] = pts


# per-instance fields that an instance filter must keep aligned (those present)
_INSTANCE_KEYS = ('gt_bboxes', 'gt_bboxes_labels', 'gt_bboxes_3d', 'gt_labels_3d',
                  'centers_2d', 'depths', 'attr_labels', 'gt_ignore_flags')


@TRANSFORMS.register_module()
class RandomShiftMono3D(BaseTransform):
    """Translate the image by a random whole number of pixels (a training augmentation).

    Draws ``dx, dy`` uniformly from ``[-max_shift, max_shift]`` (numpy's global
    generator, seeded per data-loader worker by mmengine) with probability ``prob``
    and moves the image content by them: ``img'[v + dy, u + dx] = img[v, u]``, pixels
    shifted in from outside are ``border_value``.  The camera moves with it
    (:func:`shift_cam2img`: ``cx += dx``, ``cy += dy``), so every 3D quantity
    (``gt_bboxes_3d``, ``depths``, ``denorm``, ``ground_points``) is unchanged and the
    projection of each gravity centre with the new ``cam2img`` is the shifted
    ``centers_2d``.  ``gt_bboxes`` are shifted and clipped to the image; objects whose
    2D box is left with no area are dropped from every per-instance field (counted in
    ``num_dropped``).  ``homography_matrix`` is updated; adds ``shift_offset`` (dx, dy).
    Objects keep their images' sub-cell positions from being the same in every epoch:
    a stride-s feature grid sees each object at ``s`` alignments per axis.

    Args:
        max_shift: largest shift in pixels of the network input, an int or (x, y).
        prob: probability of shifting a sample.
        border_value: fill value of the uncovered pixels.
    """

    def __init__(self, max_shift=8, prob: float = 1.0, border_value: float = 0.0) -> None:
        ms = (max_shift, max_shift) if np.isscalar(max_shift) else tuple(max_shift)
        if len(ms) != 2 or any(int(m) != m or m < 0 for m in ms):
            raise ValueError(f'RandomShiftMono3D: max_shift must be a whole number of '
                             f'pixels >= 0 or a pair of them, got {max_shift!r}')
        if not 0.0 <= prob <= 1.0:
            raise ValueError(f'RandomShiftMono3D: prob must be in [0, 1], got {prob}')
        self.max_shift = (int(ms[0]), int(ms[1]))
        self.prob = float(prob)
        self.border_value = border_value
        self.num_dropped = 0

    def draw(self) -> Tuple[int, int]:
        if self.prob < 1.0 and np.random.rand() >= self.prob:
            return 0, 0
        return (int(np.random.randint(-self.max_shift[0], self.max_shift[0] + 1)),
                int(np.random.randint(-self.max_shift[1], self.max_shift[1] + 1)))

    def transform(self, results: dict) -> dict:
        if results.get('img') is None:
            raise KeyError(f"{field_name(results, 'img')} is missing: RandomShiftMono3D "
                           'shifts an image')
        dx, dy = self.draw()
        return self.shift(results, dx, dy)

    def shift(self, results: dict, dx: int, dy: int) -> dict:
        """Apply the shift ``(dx, dy)`` (whole pixels) to ``results``."""
        record_ori_cam2img(results)
        results['shift_offset'] = (int(dx), int(dy))
        if dx == 0 and dy == 0:
            return results
        img = results['img']
        h, w = img.shape[:2]
        out = np.full_like(img, self.border_value)
        src_u, dst_u = slice(max(0, -dx), min(w, w - dx)), slice(max(0, dx), min(w, w + dx))
        src_v, dst_v = slice(max(0, -dy), min(h, h - dy)), slice(max(0, dy), min(h, h + dy))
        if src_u.start < src_u.stop and src_v.start < src_v.stop:
            out[dst_v, dst_u] = img[src_v, src_u]
        results['img'] = out
        set_cam2img(results, shift_cam2img(results['cam2img'], dx, dy))
        if results.get('centers_2d') is not None and len(results['centers_2d']):
            c2d = np.asarray(results['centers_2d'])
            results['centers_2d'] = (c2d + np.array([dx, dy], c2d.dtype)).astype(c2d.dtype)
        bboxes = results.get('gt_bboxes')
        if bboxes is not None and len(bboxes):
            arr = bboxes if isinstance(bboxes, np.ndarray) else to_numpy(bboxes.tensor)
            moved = arr.astype(np.float64) + np.array([dx, dy, dx, dy], np.float64)
            moved[:, 0::2] = np.clip(moved[:, 0::2], 0, w)
            moved[:, 1::2] = np.clip(moved[:, 1::2], 0, h)
            if isinstance(bboxes, np.ndarray):
                results['gt_bboxes'] = moved.astype(bboxes.dtype)
            else:  # mmdet HorizontalBoxes
                results['gt_bboxes'] = type(bboxes)(torch.as_tensor(
                    moved, dtype=bboxes.tensor.dtype))
            keep = (moved[:, 2] > moved[:, 0]) & (moved[:, 3] > moved[:, 1])
            if not keep.all():
                self._drop(results, keep)
        hom = np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1]], np.float32)
        if results.get('homography_matrix') is None:
            results['homography_matrix'] = hom
        else:
            results['homography_matrix'] = hom @ results['homography_matrix']
        return results

    def _drop(self, results: dict, keep: np.ndarray) -> None:
        n = len(keep)
        for key in _INSTANCE_KEYS:
            val = results.get(key)
            if val is None or len(val) != n:
                continue
            results[key] = val[torch.as_tensor(keep)] if not isinstance(val, np.ndarray) \
                else val[keep]
        self.num_dropped += int((~keep).sum())
        print_log(f"RandomShiftMono3D: {results.get('img_path', '?')}: dropped "
                  f'{int((~keep).sum())} objects shifted out of the image (total '
                  f'{self.num_dropped})', logger='current', level=logging.DEBUG)

    def __repr__(self) -> str:
        return (f'{self.__class__.__name__}(max_shift={self.max_shift}, prob={self.prob}, '
                f'border_value={self.border_value})')


def rotate_boxes_upright(boxes: np.ndarray, rotation: np.ndarray,
                         translation: np.ndarray) -> np.ndarray:
    """Move camera boxes into a rotated camera frame, keeping them upright.

    Args:
        boxes: (N, 7+) ``[x, y, z, l, h, w, ry, ...]`` camera-frame boxes, bottom centre.
        rotation, translation: the new frame maps points ``p -> R p + t``.

    Returns:
        (N, 7+) boxes: bottom centre transformed exactly, dims unchanged, ``ry`` from the
        rotated heading vector ``(cos ry, 0, -sin ry)`` projected on the new x-z plane
        (wrapped to [-pi, pi)).  Approximation: a camera roll/pitch tilts real boxes
        relative to the new camera's y axis; that tilt (the rotation's component outside
        yaw, i.e. the roll/pitch offset itself) is dropped, so corners away from the
        bottom centre move by up to ``|offset| * size`` (about 2.6 cm per metre per
        1.5 deg).
    """
    out = np.array(boxes, dtype=np.float64, copy=True)
    if len(out) == 0:
        return out
    r = np.asarray(rotation, dtype=np.float64)
    out[:, :3] = out[:, :3] @ r.T + np.asarray(translation, dtype=np.float64)
    ry = out[:, 6]
    heading = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], 1) @ r.T
    out[:, 6] = _wrap_angle(np.arctan2(-heading[:, 2], heading[:, 0]))
    return out


def _warp_hboxes(bboxes: np.ndarray, h: np.ndarray, img_hw: Tuple[int, int]) -> np.ndarray:
    """Axis-aligned bounds of homography-warped (N, 4) x1y1x2y2 boxes, clipped."""
    x1, y1, x2, y2 = bboxes[:, 0], bboxes[:, 1], bboxes[:, 2], bboxes[:, 3]
    corners = np.stack([np.stack([x1, y1], 1), np.stack([x2, y1], 1),
                        np.stack([x1, y2], 1), np.stack([x2, y2], 1)], 1)
    warped = apply_homography(h, corners)
    lo, hi = warped.min(1), warped.max(1)
    out = np.concatenate([lo, hi], 1)
    out[:, 0::2] = np.clip(out[:, 0::2], 0, img_hw[1])
    out[:, 1::2] = np.clip(out[:, 1::2], 0, img_hw[0])
    return out


@TRANSFORMS.register_module()
class ExtrinsicPerturbation(BaseTransform):
    """Rotate the camera by random roll/pitch offsets (the robustness protocol).

    Per frame, ``droll ~ N(0, roll_std)`` and ``dpitch ~ N(0, pitch_std)`` degrees are
    drawn from ``np.random.default_rng([seed, key])`` with ``key = sample_idx`` (an
    int), else a hash of ``img_path``: the same frame always gets the same offsets.
    With a ground plane (``denorm``) of pose ``(h, pitch, roll)`` the new camera has
    exactly pose ``(h, pitch + dpitch, roll + droll)`` (:func:`plane_to_pose`):
    ``R = R_cl(pitch + dpitch, roll + droll) R_cl(pitch, roll)^T`` with
    ``R_cl = level_to_camera_rotation``; without a plane, ``R = R_z(droll) R_x(dpitch)``
    in the camera frame.  The rotation is about the projection centre ``C`` (the origin
    unless ``cam2img`` has translation entries): points map ``p -> R (p - C) + C``.

    Updates: ``img`` (``cv2.warpPerspective`` with ``H = M R M^-1``, continuous pixel
    convention), ``denorm`` (transformed plane), ``gt_bboxes_3d`` (bottom centres
    exact, yaw from the rotated heading, boxes kept upright, see
    :func:`rotate_boxes_upright`), ``centers_2d``/``depths`` (recomputed from the new
    boxes: projected gravity centre and its z; without boxes ``centers_2d`` are
    warped by H), ``gt_bboxes`` (bounds of the warped corners, clipped; boxes are not
    dropped), the camera's ``ground_points`` (``p -> R (p - C) + C``) and
    ``homography_matrix``.  ``cam2img`` is unchanged.
    Adds ``cam_perturbation`` (4x4, new camera frame from old, so predictions can be
    mapped back to the original frame with its inverse), ``perturb_roll`` and
    ``perturb_pitch`` (degrees).  ``eval_ann_info`` is not modified.

    Args:
        roll_std, pitch_std: standard deviations in degrees (0: no perturbation).
        seed: base seed.
        interpolation: 'nearest', 'bilinear' or 'bicubic'.
        border_value: fill value of pixels warped in from outside the image.
    """

    def __init__(self, roll_std: float = 0.0, pitch_std: float = 0.0, seed: int = 0,
                 interpolation: str = 'bilinear', border_value: float = 0.0) -> None:
        for name, val in (('roll_std', roll_std), ('pitch_std', pitch_std)):
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f'{name}: must be a finite value >= 0, got {val}')
        if interpolation not in _INTERP:
            raise ValueError(f'interpolation: must be one of {sorted(_INTERP)}, '
                             f'got {interpolation!r}')
        self.roll_std = float(roll_std)
        self.pitch_std = float(pitch_std)
        self.seed = int(seed)
        self.interpolation = interpolation
        self.border_value = border_value
        self._fallback_rng = np.random.default_rng(self.seed)
        self._warned = False

    def _frame_key(self, results: dict) -> Optional[int]:
        idx = results.get('sample_idx')
        if idx is not None:
            try:
                if int(idx) == idx and int(idx) >= 0:
                    return int(idx)
            except (TypeError, ValueError):
                pass
            return int.from_bytes(hashlib.sha1(str(idx).encode()).digest()[:8], 'little')
        if results.get('img_path') is not None:
            return int.from_bytes(hashlib.sha1(str(results['img_path']).encode()).digest()[:8],
                                  'little')
        return None

    def draw_offsets(self, results: dict) -> Tuple[float, float]:
        """(droll, dpitch) in degrees for this frame."""
        key = self._frame_key(results)
        if key is None:
            if not self._warned:
                print_log('ExtrinsicPerturbation: no sample_idx/img_path, offsets are not '
                          'reproducible per frame', logger='current', level=logging.WARNING)
                self._warned = True
            rng = self._fallback_rng
        else:
            rng = np.random.default_rng([self.seed, key])
        z = rng.standard_normal(2)
        return float(z[0] * self.roll_std), float(z[1] * self.pitch_std)

    def rotation(self, results: dict, droll: float, dpitch: float) -> np.ndarray:
        """Camera rotation R (new frame from old) for the given offsets (degrees)."""
        if results.get('denorm') is not None:
            _, pitch, roll = plane_to_pose(get_plane(results))
            r_old = level_to_camera_rotation(pitch, roll)
            r_new = level_to_camera_rotation(pitch + np.deg2rad(dpitch),
                                             roll + np.deg2rad(droll))
            return r_new @ r_old.T
        return level_to_camera_rotation(dpitch, droll, degrees=True)

    def transform(self, results: dict) -> dict:
        cam = get_cam2img(results)
        record_ori_cam2img(results)
        droll, dpitch = self.draw_offsets(results)
        rot = self.rotation(results, droll, dpitch)
        center = camera_center(cam)
        trans = center - rot @ center
        pert = np.eye(4)
        pert[:3, :3], pert[:3, 3] = rot, trans
        hom = rotation_homography(cam, rot)

        if results.get('img') is not None:
            img = results['img']
            h_img, w_img = img.shape[:2]
            if droll != 0.0 or dpitch != 0.0:
                warped = cv2.warpPerspective(img, to_opencv_pixels(hom), (w_img, h_img),
                                             flags=_INTERP[self.interpolation],
                                             borderMode=cv2.BORDER_CONSTANT,
                                             borderValue=self.border_value)
                results['img'] = warped.reshape(img.shape)
            img_hw = (h_img, w_img)
        else:
            img_hw = tuple(results['img_shape'][:2])

        if results.get('denorm') is not None:
            results['denorm'] = transform_plane(get_plane(results), rot, trans).astype(np.float32)
        if results.get('ground_points') is not None:
            pts = np.asarray(results['ground_points'], np.float64).reshape(-1, 3)
            results['ground_points'] = (pts @ rot.T + trans).astype(np.float32)

        boxes = results.get('gt_bboxes_3d')
        has_boxes = boxes is not None and len(boxes) > 0
        if has_boxes:
            if not isinstance(boxes, CameraInstance3DBoxes):
                raise TypeError(f"{field_name(results, 'gt_bboxes_3d')}: expected "
                                f'CameraInstance3DBoxes, got {type(boxes).__name__}')
            new = rotate_boxes_upright(to_numpy(boxes.tensor), rot, trans)
            results['gt_bboxes_3d'] = boxes.new_box(
                torch.as_tensor(new, dtype=boxes.tensor.dtype))
            gravity = to_numpy(results['gt_bboxes_3d'].gravity_center).astype(np.float64)
            if results.get('centers_2d') is not None:
                uv, _ = project_points(gravity, cam)
                results['centers_2d'] = uv.astype(np.asarray(results['centers_2d']).dtype)
            if results.get('depths') is not None:
                results['depths'] = gravity[:, 2].astype(np.asarray(results['depths']).dtype)
        elif results.get('centers_2d') is not None and len(results['centers_2d']):
            c2d = np.asarray(results['centers_2d'])
            results['centers_2d'] = apply_homography(hom, c2d).astype(c2d.dtype)

        bboxes = results.get('gt_bboxes')
        if bboxes is not None and len(bboxes):
            if isinstance(bboxes, np.ndarray):
                results['gt_bboxes'] = _warp_hboxes(bboxes.astype(np.float64), hom,
                                                    img_hw).astype(bboxes.dtype)
            else:  # mmdet HorizontalBoxes
                warped = _warp_hboxes(to_numpy(bboxes.tensor).astype(np.float64), hom, img_hw)
                results['gt_bboxes'] = type(bboxes)(torch.as_tensor(
                    warped, dtype=bboxes.tensor.dtype))

        hom32 = hom.astype(np.float32)
        if results.get('homography_matrix') is None:
            results['homography_matrix'] = hom32
        else:
            results['homography_matrix'] = hom32 @ results['homography_matrix']
        results['cam_perturbation'] = pert
        results['perturb_roll'] = droll
        results['perturb_pitch'] = dpitch
        return results

    def __repr__(self) -> str:
        return (f'{self.__class__.__name__}(roll_std={self.roll_std}, '
                f'pitch_std={self.pitch_std}, seed={self.seed}, '
                f'interpolation={self.interpolation!r})')

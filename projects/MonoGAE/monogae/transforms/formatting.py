"""``PackMonoGAEInputs``: mmdet3d packing plus the ground-map targets."""
from typing import Sequence

import numpy as np
import torch
from mmdet3d.datasets.transforms import Pack3DDetInputs
from mmdet3d.registry import TRANSFORMS

_BASE_META_KEYS = ('img_path', 'ori_shape', 'img_shape', 'lidar2img', 'depth2img', 'cam2img',
                   'pad_shape', 'scale_factor', 'flip', 'pcd_horizontal_flip',
                   'pcd_vertical_flip', 'box_mode_3d', 'box_type_3d', 'img_norm_cfg',
                   'num_pts_feats', 'pcd_trans', 'sample_idx', 'pcd_scale_factor',
                   'pcd_rotation', 'pcd_rotation_angle', 'lidar_path',
                   'transformation_3d_flow', 'trans_mat', 'affine_aug', 'sweep_img_metas',
                   'ori_cam2img', 'cam2global', 'crop_offset', 'img_crop_offset',
                   'resize_img_shape', 'lidar2cam', 'ori_lidar2img', 'num_ref_frames',
                   'num_views', 'ego2global', 'axis_align_matrix')
MONOGAE_META_KEYS = _BASE_META_KEYS + ('denorm', 'flip_direction', 'cam_perturbation',
                                       'perturb_roll', 'perturb_pitch', 'homography_matrix')
DEFAULT_KEYS = ('img', 'gt_bboxes', 'gt_bboxes_labels', 'gt_bboxes_3d', 'gt_labels_3d',
                'centers_2d', 'depths')
_GROUND_KEYS = ('gt_ground_map', 'gt_ground_mask', 'ground_prior_map')


@TRANSFORMS.register_module()
class PackMonoGAEInputs(Pack3DDetInputs):
    """``Pack3DDetInputs`` that also packs the ground-map targets.

    When present in the results (whether or not listed in ``keys``):

    * ``gt_ground_map`` (Hg, Wg, C) -> ``data_sample.gt_ground_map`` (C, Hg, Wg)
      float32 tensor;
    * ``gt_ground_mask`` (Hg, Wg) -> ``data_sample.gt_ground_mask`` (Hg, Wg) bool tensor;
    * ``ground_prior_map`` (Hg, Wg, 4) (``GenerateCameraGroundPrior``) ->
      ``data_sample.ground_prior_map`` (4, Hg, Wg) float32 tensor (an input, also at
      test time).

    Default ``meta_keys`` = mmdet3d's defaults plus ``denorm``, ``flip_direction``,
    ``cam_perturbation``, ``perturb_roll``, ``perturb_pitch`` and
    ``homography_matrix`` (``cam2img``, ``ori_cam2img``, ``flip``, ``scale_factor``,
    ``pad_shape``, ``img_shape``, ``ori_shape``, ``sample_idx`` and ``img_path`` are
    already among mmdet3d's).
    """

    def __init__(self, keys: Sequence[str] = DEFAULT_KEYS,
                 meta_keys: Sequence[str] = MONOGAE_META_KEYS) -> None:
        super().__init__(keys=tuple(k for k in keys if k not in _GROUND_KEYS),
                         meta_keys=tuple(meta_keys))

    def pack_single_results(self, results: dict) -> dict:
        packed = super().pack_single_results(results)
        sample = packed['data_samples']
        gmap = results.get('gt_ground_map')
        if gmap is not None:
            gmap = np.asarray(gmap)
            if gmap.ndim != 3:
                raise ValueError(f"results['gt_ground_map']: expected (Hg, Wg, C), got "
                                 f'shape {gmap.shape}')
            sample.gt_ground_map = torch.from_numpy(
                np.ascontiguousarray(gmap.transpose(2, 0, 1), dtype=np.float32))
        prior = results.get('ground_prior_map')
        if prior is not None:
            prior = np.asarray(prior)
            if prior.ndim != 3 or prior.shape[2] != 4:
                raise ValueError(f"results['ground_prior_map']: expected (Hg, Wg, 4), got "
                                 f'shape {prior.shape}')
            sample.ground_prior_map = torch.from_numpy(
                np.ascontiguousarray(prior.transpose(2, 0, 1), dtype=np.float32))
        gmask = results.get('gt_ground_mask')
        if gmask is not None:
            gmask = np.asarray(gmask)
            if gmask.ndim != 2:
                raise ValueError(f"results['gt_ground_mask']: expected (Hg, Wg), got "
                                 f'shape {gmask.shape}')
            sample.gt_ground_mask = torch.from_numpy(np.ascontiguousarray(gmask, dtype=bool))
        return packed

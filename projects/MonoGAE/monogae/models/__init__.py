"""monogae.models: the MonoGAE detector and its components (registered in mmdet3d's
``MODELS``; ``Center2DL1Cost`` in ``TASK_UTILS``)."""
from .dense_head import DenseProposalHead
from .coder import (alpha_to_ry, angle_to_bin, bin_to_angle, boxes_to_original,
                    decode_boxes, depth_from_logit, depth_to_logit, encode_targets,
                    ry_to_alpha, wrap_angle)
from .denoising import denoising_attn_mask, noised_references
from .detector import MonoGAE
from .ground_module import GroundFeatureModule
from .head import MonoGAEHead
from .layers import (EfficientMultiheadAttention, GroundCrossAttention, GroundEncoder,
                     GroundGuidedDecoder, VisualEncoder, build_deformable_attention)
from .losses import (Center2DL1Cost, GroundPlaneMapLoss, LaplacianDepthLoss,
                     MultiBinAngleLoss)
from .tta import MonoGAETTAModel, flip_tta_config, flip_tta_pipeline, merge_views

__all__ = [
    'MonoGAE', 'DenseProposalHead', 'GroundFeatureModule', 'VisualEncoder', 'GroundEncoder', 'GroundGuidedDecoder',
    'GroundCrossAttention', 'EfficientMultiheadAttention', 'MonoGAEHead',
    'LaplacianDepthLoss', 'GroundPlaneMapLoss', 'MultiBinAngleLoss', 'Center2DL1Cost',
    'build_deformable_attention', 'encode_targets', 'decode_boxes', 'boxes_to_original',
    'wrap_angle', 'alpha_to_ry', 'ry_to_alpha', 'angle_to_bin', 'bin_to_angle',
    'depth_from_logit', 'depth_to_logit', 'MonoGAETTAModel', 'flip_tta_config',
    'flip_tta_pipeline', 'merge_views', 'noised_references', 'denoising_attn_mask'
]

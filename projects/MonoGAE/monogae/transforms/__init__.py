"""monogae.transforms: pipeline transforms registered in mmdet3d's ``TRANSFORMS``.

``GenerateGroundPlaneMap``, ``GenerateCameraGroundPrior``, ``ResizeMono3D``,
``RandomFlipMono3D``, ``RandomShiftMono3D``, ``ExtrinsicPerturbation`` and ``PackMonoGAEInputs``.
"""
from .formatting import MONOGAE_META_KEYS, PackMonoGAEInputs
from .geometric import (ExtrinsicPerturbation, RandomFlipMono3D, RandomShiftMono3D,
                        ResizeMono3D, rotate_boxes_upright)
from .ground_map import GenerateCameraGroundPrior, GenerateGroundPlaneMap
from .synthetic import make_results

__all__ = ['GenerateGroundPlaneMap', 'GenerateCameraGroundPrior', 'ResizeMono3D',
           'RandomFlipMono3D', 'RandomShiftMono3D', 'ExtrinsicPerturbation', 'PackMonoGAEInputs', 'MONOGAE_META_KEYS',
           'rotate_boxes_upright', 'make_results']

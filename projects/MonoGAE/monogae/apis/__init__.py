"""Inference for users: a trained model on images of one fixed roadside camera."""
from .calib import CalibrationError, read_cam2img, read_denorm
from .export import OUTPUT_NAMES, decode_outputs, export_torchscript
from .inferencer import InferenceError, MonoGAEInferencer

__all__ = ['CalibrationError', 'InferenceError', 'MonoGAEInferencer', 'OUTPUT_NAMES',
           'decode_outputs', 'export_torchscript', 'read_cam2img', 'read_denorm']

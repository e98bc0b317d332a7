"""TorchScript export of the MonoGAE inference graph.

What exports: the network from the normalised input image to the raw outputs of the
last decoder layer and the predicted ground-plane map (:data:`OUTPUT_NAMES`), with the
ground-plane depth fused in (``depth_from_ground``), as a traced TorchScript module
that ``torch.jit.load`` runs without this package, mmcv or mmdet.

What does not:

* the graph is traced for **one input size and one camera** (``img_shape`` and the
  intrinsics of the network input are constants in it; a roadside camera is fixed).
  Re-export for another camera or size; :func:`export_torchscript` checks the traced
  graph against the eager model on the example input;
* the compiled CPU deformable-attention kernel (``monogae.ops``, called through ctypes)
  is invisible to the tracer, so the export records mmcv's pure-PyTorch path
  (``grid_sample``): equal within float32 rounding, about as fast as the eager model
  before this project's kernel (``tools/benchmark.py``: ``latency_ms_before``);
* post-processing (top-k, decoding to 3D boxes in the original camera, flip/resize
  undo) stays in Python: :func:`decode_outputs` applies the head's own
  ``predict_by_feat`` to the graph's outputs;
* ONNX: not provided. The same trace feeds ``torch.onnx.export``, but mmcv's fallback
  needs ``grid_sample`` (opset >= 16) and the ``onnx`` package is not a dependency;
  untested, so not claimed.
"""
import warnings
from typing import Dict, List, Tuple

import torch
from torch import Tensor, nn

__all__ = ['OUTPUT_NAMES', 'InferenceGraph', 'export_torchscript', 'decode_outputs']

#: outputs of the exported graph, in order; head outputs are (B, Q, ...) of the last
#: decoder layer, ``ground_map`` is (B, 4, Hg, Wg) (or (B, 1, Hg, Wg) in depth mode)
OUTPUT_NAMES = ('cls', 'center', 'lrtb', 'depth', 'depth_log_var', 'dim_res',
                'angle_cls', 'angle_res', 'ground_map')


class InferenceGraph(nn.Module):
    """``imgs`` (B, 3, H, W), normalised like the data preprocessor's output ->
    tuple of :data:`OUTPUT_NAMES` tensors, for fixed ``data_samples`` (their metainfo:
    ``img_shape``, ``cam2img``, ``batch_input_shape``...)."""

    def __init__(self, model: nn.Module, data_samples: List) -> None:
        super().__init__()
        if (getattr(model, 'test_cfg', None) or {}).get('output', 'decoder') != 'decoder':
            raise ValueError("export: only test_cfg.output='decoder' is exported (the "
                             "dense proposal outputs need the local-maximum selection "
                             "in Python)")
        self.model = model
        self.data_samples = data_samples
        self.metas = [ds.metainfo for ds in data_samples]

    def forward(self, imgs: Tensor) -> Tuple[Tensor, ...]:
        m = self.model
        feats, fine = m.extract_feats(imgs)
        head_in, ground_out = m.forward_transformer(feats, self.data_samples,
                                                    tuple(imgs.shape[-2:]), fine_feat=fine)
        # the decoder's outputs are exported (a proposal head's dense outputs only
        # select the queries)
        head_in.pop('dense_outs', None)
        outs = m.bbox_head(**head_in, last_only=True, batch_img_metas=self.metas)
        res = [outs[k][0] for k in OUTPUT_NAMES[:-1]]
        gmap = ground_out.get('ground_map')
        res.append(gmap if gmap is not None else imgs.new_zeros((imgs.shape[0], 0, 1, 1)))
        return tuple(res)


def export_torchscript(model: nn.Module, data: Dict, path: str = None,
                       atol: float = 1e-3) -> Tuple[torch.jit.ScriptModule, float]:
    """Trace the inference graph of ``model`` on ``data`` (a collated batch, as given
    to ``model.test_step``) and check it against the eager model.

    Args:
        model: a MonoGAE detector (eval mode is set here).
        data: ``dict(inputs=..., data_samples=...)`` before the data preprocessor.
        path: where to save the TorchScript file (optional).
        atol: largest accepted difference between traced and eager outputs.

    Returns:
        ``(traced module, max abs difference from the eager model)``.

    Raises:
        RuntimeError: the traced graph differs from the eager model by more than
            ``atol`` (nothing is saved then).
    """
    from monogae.ops import msda as msda_mod
    model.eval()
    with torch.no_grad():
        batch = model.data_preprocessor(data, False)
    imgs = batch['inputs']['imgs']
    graph = InferenceGraph(model, batch['data_samples']).eval()
    previous = msda_mod._backend_override
    msda_mod.set_msda_backend('mmcv')  # traceable: the ctypes kernel is not
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # the tracer warns about every Python value it freezes (shapes, the camera):
            # intended here, see the module docstring
            warnings.simplefilter('ignore', torch.jit.TracerWarning)
            traced = torch.jit.trace(graph, (imgs, ), check_trace=False, strict=False)
            ref = graph(imgs)
    finally:
        msda_mod.set_msda_backend(previous)
    with torch.no_grad():
        got = traced(imgs)
        eager = graph(imgs)  # eager with the default (fast) backend
    diff = 0.0
    for name, a, b, c in zip(OUTPUT_NAMES, ref, got, eager):
        if a.shape != b.shape:
            raise RuntimeError(f'export: output {name} has shape {tuple(b.shape)}, '
                               f'eager {tuple(a.shape)}')
        if a.numel():
            diff = max(diff, float((a - b).abs().max()), float((c - b).abs().max()))
    if not diff <= atol:
        raise RuntimeError(f'export: traced graph differs from the eager model by {diff:.3g} '
                           f'(> {atol})')
    if path:
        traced.save(path)
    return traced, diff


def decode_outputs(model: nn.Module, outputs: Tuple[Tensor, ...], metas: List[dict]):
    """Boxes from the exported graph's outputs with the head's own post-processing.

    Returns ``(results_3d, results_2d)`` as ``model.bbox_head.predict_by_feat``.
    """
    outs = dict(zip(OUTPUT_NAMES[:-1], outputs[:-1]))
    return model.bbox_head.predict_by_feat(outs, metas)

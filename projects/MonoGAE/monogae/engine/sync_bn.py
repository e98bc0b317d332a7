"""BatchNorm statistics over all processes of a CPU (gloo) training run.

``torch.nn.SyncBatchNorm`` and mmcv's ``SyncBN`` run on CUDA only.  On a small CPU
machine the main job trains with several one-thread processes of one frame each
(``tools/demo.py --procs``); with per-process BatchNorm the statistics of a training
step then come from one frame instead of the batch, and the model learns worse
(docs/learning.md: the depth of the direct candidate 1.67 -> 2.33 m after the same 1200
steps).  :class:`CPUSyncBatchNorm` computes them over the whole distributed batch with
two ``all_reduce`` calls per layer and step (the forward's sums, the backward's gradient
sums), so ``P`` processes of ``B / P`` frames train the model of one process of ``B``
frames.

* :func:`convert_cpu_sync_bn` swaps every ``_BatchNorm`` of a module for it (weights,
  running statistics and mode carried over), like ``SyncBatchNorm.convert_sync_batchnorm``;
* :class:`CPUSyncBNDistributedDataParallel` (registered model wrapper) converts, then
  wraps like mmengine's ``MMDistributedDataParallel``; :func:`monogae.compat.
  cpu_distributed_cfg` makes it the wrapper of CPU runs (``cpu_sync_bn=False`` in a
  config keeps per-process BatchNorm).

Without an initialised process group, with one process, in eval mode or without
``track_running_stats`` batch statistics, the layer is ``F.batch_norm`` itself.
"""
import torch
import torch.distributed as dist
import torch.nn.functional as F
from mmengine.model import MMDistributedDataParallel
from mmengine.registry import MODEL_WRAPPERS
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

__all__ = ['CPUSyncBatchNorm', 'convert_cpu_sync_bn', 'CPUSyncBNDistributedDataParallel']


def _channel_view(t, ndim):
    return t.view(1, -1, *([1] * (ndim - 2)))


class _SyncBNFunction(torch.autograd.Function):
    """Batch normalisation (training mode) with statistics over all processes."""

    @staticmethod
    def forward(ctx, x, weight, bias, eps, group):
        dims = [0] + list(range(2, x.dim()))
        c = x.shape[1]
        count = x.new_tensor([float(x.numel() // c)])
        stats = torch.cat([x.sum(dims), (x * x).sum(dims), count])
        dist.all_reduce(stats, group=group)
        total = stats[-1]
        mean = stats[:c] / total
        var = (stats[c:2 * c] / total - mean * mean).clamp(min=0.0)
        invstd = torch.rsqrt(var + eps)
        xhat = (x - _channel_view(mean, x.dim())) * _channel_view(invstd, x.dim())
        y = xhat
        if weight is not None:
            y = y * _channel_view(weight, x.dim()) + _channel_view(bias, x.dim())
        ctx.save_for_backward(xhat, invstd, weight, total)
        ctx.group = group
        ctx.has_weight = weight is not None
        ctx.mark_non_differentiable(mean, var, total)
        return y, mean, var, total

    @staticmethod
    def backward(ctx, dy, _dmean, _dvar, _dtotal):
        xhat, invstd, weight, total = ctx.saved_tensors
        dims = [0] + list(range(2, dy.dim()))
        c = dy.shape[1]
        sum_dy = dy.sum(dims)
        sum_dy_xhat = (dy * xhat).sum(dims)
        grad_weight = sum_dy_xhat if ctx.has_weight else None
        grad_bias = sum_dy if ctx.has_weight else None
        # the normalisation's gradient needs the sums over the whole batch
        sums = torch.cat([sum_dy, sum_dy_xhat])
        dist.all_reduce(sums, group=ctx.group)
        mean_dy = _channel_view(sums[:c] / total, dy.dim())
        mean_dy_xhat = _channel_view(sums[c:] / total, dy.dim())
        scale = invstd if weight is None else invstd * weight
        dx = _channel_view(scale, dy.dim()) * (dy - mean_dy - xhat * mean_dy_xhat)
        return dx, grad_weight, grad_bias, None, None


class CPUSyncBatchNorm(_BatchNorm):
    """``BatchNorm{1,2,3}d`` whose training-mode statistics span every process of the
    default (or the given) process group; input ``(N, C, ...)``."""

    def __init__(self, num_features, eps=1e-5, momentum=0.1, affine=True,
                 track_running_stats=True, process_group=None, device=None, dtype=None):
        super().__init__(num_features, eps, momentum, affine, track_running_stats,
                         device=device, dtype=dtype)
        self.process_group = process_group

    def _check_input_dim(self, input):
        if input.dim() < 2:
            raise ValueError(f'expected at least 2D input (got {input.dim()}D input)')

    def _synced(self) -> bool:
        return (self.training and dist.is_available() and dist.is_initialized() and
                dist.get_world_size(self.process_group) > 1)

    def forward(self, input):
        self._check_input_dim(input)
        if not self._synced():
            return super().forward(input)
        momentum = 0.0 if self.momentum is None else self.momentum
        if self.track_running_stats and self.num_batches_tracked is not None:
            self.num_batches_tracked.add_(1)
            if self.momentum is None:  # cumulative moving average
                momentum = 1.0 / float(self.num_batches_tracked)
        y, mean, var, total = _SyncBNFunction.apply(
            input, self.weight, self.bias, self.eps, self.process_group)
        if self.track_running_stats:
            with torch.no_grad():
                unbiased = var * (total / (total - 1).clamp(min=1.0))
                self.running_mean.mul_(1 - momentum).add_(mean.detach() * momentum)
                self.running_var.mul_(1 - momentum).add_(unbiased.detach() * momentum)
        return y


def convert_cpu_sync_bn(module: nn.Module, process_group=None) -> nn.Module:
    """``module`` with every ``_BatchNorm`` replaced by :class:`CPUSyncBatchNorm` (same
    parameters, buffers, ``requires_grad`` and training mode); returns the new root."""
    out = module
    if isinstance(module, _BatchNorm) and not isinstance(module, CPUSyncBatchNorm):
        out = CPUSyncBatchNorm(module.num_features, module.eps, module.momentum,
                               module.affine, module.track_running_stats, process_group)
        if module.affine:
            with torch.no_grad():
                out.weight = module.weight
                out.bias = module.bias
        out.running_mean = module.running_mean
        out.running_var = module.running_var
        out.num_batches_tracked = module.num_batches_tracked
        out.training = module.training
        if hasattr(module, 'qconfig'):
            out.qconfig = module.qconfig
    for name, child in module.named_children():
        new = convert_cpu_sync_bn(child, process_group)
        if new is not child:
            out.add_module(name, new)
    return out


@MODEL_WRAPPERS.register_module()
class CPUSyncBNDistributedDataParallel(MMDistributedDataParallel):
    """mmengine's ``MMDistributedDataParallel`` after :func:`convert_cpu_sync_bn`
    (CPU / gloo training: BatchNorm statistics over the whole distributed batch)."""

    def __init__(self, module, detect_anomalous_params: bool = False, **kwargs):
        module = convert_cpu_sync_bn(module)
        super().__init__(module=module, detect_anomalous_params=detect_anomalous_params,
                         **kwargs)

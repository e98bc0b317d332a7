"""Losses and match costs of MonoGAE (registered in mmdet3d's ``MODELS`` / ``TASK_UTILS``).

* :class:`LaplacianDepthLoss` - Laplacian aleatoric-uncertainty depth loss (MonoDETR /
  MonoDLE form) ``sqrt(2) * exp(-log_var) * |d - d*| + log_var``; zero for a perfect
  depth with ``log_var = 0``.
* :class:`GroundPlaneMapLoss` - masked L1 between the predicted and the target ground
  map (C, Hg, Wg), averaged over valid cells and channels.
* :class:`MultiBinAngleLoss` - heading: cross-entropy over the bins plus L1 on the
  residual of the ground-truth bin.
* :class:`Center2DL1Cost` - Hungarian match cost on projected 3D centres (L1 on
  coordinates normalised by the image size).
"""
import math
from typing import Optional

import torch
import torch.nn.functional as F
from mmdet.models.losses.utils import weight_reduce_loss
from mmdet.models.task_modules.assigners.match_cost import BaseMatchCost
from mmdet.utils import reduce_mean
from mmdet3d.registry import MODELS, TASK_UTILS
from mmengine.structures import InstanceData
from torch import Tensor, nn

__all__ = ['LaplacianDepthLoss', 'GroundPlaneMapLoss', 'MultiBinAngleLoss', 'Center2DL1Cost']


def _check_reduction(reduction: str) -> str:
    if reduction not in ('none', 'mean', 'sum'):
        raise ValueError(f"reduction must be 'none', 'mean' or 'sum', got {reduction!r}")
    return reduction


@MODELS.register_module()
class LaplacianDepthLoss(nn.Module):
    """Laplacian aleatoric-uncertainty depth loss.

    ``loss = sqrt(2) * exp(-log_var) * |pred - target| + log_var`` per object.

    Args:
        loss_weight (float): multiplier.  reduction (str): 'none' | 'mean' | 'sum'.
    """

    def __init__(self, loss_weight: float = 1.0, reduction: str = 'mean') -> None:
        super().__init__()
        self.loss_weight = loss_weight
        self.reduction = _check_reduction(reduction)

    def forward(self, pred: Tensor, log_var: Tensor, target: Tensor,
                weight: Optional[Tensor] = None, avg_factor: Optional[float] = None,
                reduction_override: Optional[str] = None) -> Tensor:
        """pred, log_var, target, weight: (N,) -> scalar (or (N,) for 'none')."""
        if not (pred.shape == log_var.shape == target.shape):
            raise ValueError(f'LaplacianDepthLoss: shapes differ: pred {tuple(pred.shape)}, '
                             f'log_var {tuple(log_var.shape)}, target {tuple(target.shape)}')
        reduction = _check_reduction(reduction_override or self.reduction)
        loss = math.sqrt(2.0) * torch.exp(-log_var) * (pred - target).abs() + log_var
        return self.loss_weight * weight_reduce_loss(loss, weight, reduction, avg_factor)


@MODELS.register_module()
class GroundPlaneMapLoss(nn.Module):
    """Masked L1 loss on the ground map.

    Args:
        loss_weight (float): multiplier.

    ``forward(pred (B, C, Hg, Wg), target (B, C, Hg, Wg), mask (B, Hg, Wg) bool)``
    returns the mean absolute error over valid cells and channels (0, still connected
    to ``pred``'s graph, when no cell is valid).  Non-finite targets in valid cells
    raise a ``ValueError``.
    """

    def __init__(self, loss_weight: float = 1.0) -> None:
        super().__init__()
        self.loss_weight = loss_weight

    def forward(self, pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
        if pred.shape != target.shape:
            raise ValueError(f'GroundPlaneMapLoss: pred {tuple(pred.shape)} and target '
                             f'{tuple(target.shape)} (gt_ground_map) differ in shape')
        if mask.shape != (pred.shape[0], ) + pred.shape[2:]:
            raise ValueError(f'GroundPlaneMapLoss: mask (gt_ground_mask) has shape '
                             f'{tuple(mask.shape)}, expected {(pred.shape[0], ) + pred.shape[2:]}')
        mask = mask.bool()
        m = mask[:, None].expand_as(pred)
        tgt = target[m]
        if not torch.isfinite(tgt).all():
            raise ValueError('GroundPlaneMapLoss: gt_ground_map has non-finite values '
                             'in cells marked valid by gt_ground_mask')
        # the mean count of valid cells over the training processes (1 process: the
        # count): with the gradients averaged by DDP the loss is the mean over all
        # processes' valid cells, as in one process with the whole batch (the counts
        # differ between frames where only the refined cells are supervised)
        num = float(reduce_mean(m.sum().to(pred.dtype)))
        if num == 0:
            return pred.sum() * 0.0
        return self.loss_weight * (pred[m] - tgt).abs().sum() / num


@MODELS.register_module()
class MultiBinAngleLoss(nn.Module):
    """Multi-bin heading loss: CE over bins + L1 on the ground-truth bin's residual.

    Args:
        num_bins (int): number of bins.  loss_weight (float): multiplier.
        reg_weight (float): weight of the residual term relative to the CE term.

    ``forward(bin_logits (N, K), residuals (N, K), bin_target (N,) long,
    res_target (N,), avg_factor)``: per object ``CE + reg_weight * |res - res*|``,
    summed and divided by ``avg_factor`` (default N).
    """

    def __init__(self, num_bins: int = 12, loss_weight: float = 1.0,
                 reg_weight: float = 1.0) -> None:
        super().__init__()
        self.num_bins = num_bins
        self.loss_weight = loss_weight
        self.reg_weight = reg_weight

    def forward(self, bin_logits: Tensor, residuals: Tensor, bin_target: Tensor,
                res_target: Tensor, avg_factor: Optional[float] = None) -> Tensor:
        if bin_logits.shape[-1] != self.num_bins or residuals.shape != bin_logits.shape:
            raise ValueError(f'MultiBinAngleLoss: expected (N, {self.num_bins}) logits and '
                             f'residuals, got {tuple(bin_logits.shape)}, {tuple(residuals.shape)}')
        if len(bin_target) == 0:
            return (bin_logits.sum() + residuals.sum()) * 0.0
        ce = F.cross_entropy(bin_logits, bin_target, reduction='none')
        res = residuals.gather(1, bin_target[:, None])[:, 0]
        loss = ce + self.reg_weight * (res - res_target).abs()
        return self.loss_weight * weight_reduce_loss(loss, None, 'mean', avg_factor)


@TASK_UTILS.register_module()
class Center2DL1Cost(BaseMatchCost):
    """L1 match cost between projected 3D centres, normalised by the image size.

    Reads ``pred_instances.centers_2d`` (P, 2) and ``gt_instances.centers_2d`` (G, 2) in
    pixels and ``img_meta['img_shape']`` (H, W); returns (P, G) ``weight * L1``.
    """

    def __call__(self, pred_instances: InstanceData, gt_instances: InstanceData,
                 img_meta: Optional[dict] = None, **kwargs) -> Tensor:
        pred = pred_instances.centers_2d
        gt = gt_instances.centers_2d
        if img_meta is not None and 'img_shape' in img_meta:
            h, w = img_meta['img_shape'][:2]
            factor = pred.new_tensor([w, h])
            pred, gt = pred / factor, gt / factor
        return torch.cdist(pred, gt, p=1) * self.weight

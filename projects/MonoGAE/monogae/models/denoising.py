"""Query denoising (DN-DETR, Li et al. 2022; DINO's denoising groups) for the decoder
that refines the dense head's proposals (``MonoGAEHead(refine_proposals=True)``).

In training, every ground-truth object also enters the decoder as extra queries
built from a *noised* copy of its 2D reference: the projected centre shifted by up to
``center_noise`` times half the 2D box, the extents ``(l, r, t, b)`` scaled by up to
``1 +- extent_noise`` (uniform noise).  Such a query is made exactly like a selected
proposal (:meth:`DenseProposalHead.denoising_queries`): its content is the projected
encoder token of the cell under the noised centre, its position the sine encoding of
the noised centre, its bases for the residual head the dense outputs of that cell, its
extents the noised ones.  Each one is trained to reconstruct its own object (a fixed
assignment, no matching) with the decoder's losses (keys ``dn.loss_*``).  The decoder
thereby learns to correct a proposal near an object from many more examples per step
than the one-to-one matching gives, and the matched queries' assignment gets more
stable (DN-DETR's argument).  There is no label noise: the queries' content comes from
image features, not from a label embedding.

Layout of the decoder's queries in training: ``num_matching`` selected proposals
first, then ``num_groups`` groups of ``group_size`` denoising queries (``group_size``
is the largest object count of the batch; an image with fewer objects repeats its
objects cyclically with fresh noise, one without objects gets background queries at
random cells).  Self-attention mask (:func:`denoising_attn_mask`): the matching
queries see only each other (at test time there are no denoising queries), a
denoising group sees itself and the matching queries, not the other groups.
"""
from typing import Optional, Tuple

import torch
from torch import Tensor

__all__ = ['noised_references', 'denoising_attn_mask', 'check_denoising_cfg']


def noised_references(center: Tensor, lrtb: Tensor, center_noise: float,
                      extent_noise: float, generator: Optional[torch.Generator] = None,
                      eps: float = 1e-4) -> Tuple[Tensor, Tensor]:
    """Noised 2D references of objects.

    Args:
        center: (N, 2) projected centres normalised by the input's (W, H).
        lrtb: (N, 4) extents ``(l, r, t, b)`` around the centre normalised by
            (W, W, H, H) (negative where a truncated object's centre lies outside its
            2D box).
        center_noise: the centre moves by ``U(-1, 1) * center_noise * (w, h) / 2`` with
            ``w = l + r``, ``h = t + b`` (DN-DETR's lambda_1).
        extent_noise: each extent is multiplied by ``1 + U(-1, 1) * extent_noise``
            (DN-DETR's lambda_2).
    Returns:
        ``(center, lrtb)`` noised, clamped to ``[eps, 1 - eps]`` (the range the
        decoder's ``inverse_sigmoid`` references live in).
    """
    n = center.shape[0]
    u = torch.rand((n, 6), generator=generator, dtype=center.dtype,
                   device='cpu').to(center.device) * 2.0 - 1.0
    half = torch.stack([lrtb[:, 0] + lrtb[:, 1], lrtb[:, 2] + lrtb[:, 3]], -1).abs() / 2
    c = center + u[:, :2] * float(center_noise) * half
    e = lrtb.clamp(min=eps) * (1.0 + u[:, 2:] * float(extent_noise))
    return c.clamp(eps, 1 - eps), e.clamp(eps, 1 - eps)


def denoising_attn_mask(num_matching: int, num_groups: int, group_size: int,
                        device=None) -> Tensor:
    """(Q, Q) bool self-attention mask, ``Q = num_matching + num_groups *
    group_size``, True = blocked: matching queries do not see denoising queries, a
    denoising group does not see the other groups (it sees itself and the matching
    queries)."""
    q = num_matching + num_groups * group_size
    mask = torch.zeros((q, q), dtype=torch.bool, device=device)
    mask[:num_matching, num_matching:] = True
    for g in range(num_groups):
        lo = num_matching + g * group_size
        hi = lo + group_size
        mask[lo:hi, num_matching:lo] = True
        mask[lo:hi, hi:] = True
    return mask


def check_denoising_cfg(cfg: Optional[dict]) -> Optional[dict]:
    """Validated ``MonoGAE(denoising=...)`` settings with defaults, or None (off).

    Keys: ``num_groups`` (int >= 1, default 1), ``center_noise`` (>= 0, 0.4),
    ``extent_noise`` (in [0, 1), 0.4), ``loss_weight`` (> 0, 1.0: factor on the
    denoising queries' losses)."""
    if cfg is None:
        return None
    cfg = dict(cfg)
    out = dict(num_groups=int(cfg.pop('num_groups', 1)),
               center_noise=float(cfg.pop('center_noise', 0.4)),
               extent_noise=float(cfg.pop('extent_noise', 0.4)),
               loss_weight=float(cfg.pop('loss_weight', 1.0)))
    if cfg:
        raise ValueError(f'denoising: unknown keys {sorted(cfg)} (num_groups, '
                         'center_noise, extent_noise, loss_weight)')
    if out['num_groups'] < 1:
        raise ValueError(f"denoising.num_groups must be >= 1, got {out['num_groups']}")
    if not out['center_noise'] >= 0:
        raise ValueError(f"denoising.center_noise must be >= 0, got {out['center_noise']}")
    if not 0 <= out['extent_noise'] < 1:
        raise ValueError('denoising.extent_noise must be in [0, 1), got '
                         f"{out['extent_noise']}")
    if not out['loss_weight'] > 0:
        raise ValueError(f"denoising.loss_weight must be > 0, got {out['loss_weight']}")
    return out

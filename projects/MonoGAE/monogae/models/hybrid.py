"""One-to-many supervision of the decoder in training: hybrid matching (H-DETR,
Jia et al. 2023), adapted to the selected queries of a two-stage detector.

Besides the ``num_matching`` one-to-one queries (the top cells of the proposal head,
matched one-to-one by the Hungarian assigner and the only queries at test time), the
decoder runs a second set of ``num_queries`` queries selected the same way (the top
``num_queries`` cells, so the best cells are in both sets).  The two sets do not see
each other in self-attention.  The second set is matched by the same assigner to the
ground truth repeated ``repeat`` times, so every object trains up to ``repeat`` of
its queries: more positive samples per step, the lever of one-to-many assignment for
short schedules (the MonoDETR authors' code trains with query groups for the same
reason).  Test time is unchanged.
"""
from __future__ import annotations

from typing import Dict, List, Optional

import torch
from torch import Tensor


def check_one_to_many_cfg(cfg: Optional[dict]) -> Optional[dict]:
    """Validated ``MonoGAE(one_to_many=...)`` settings with defaults, or None (off).

    Keys: ``num_queries`` (int >= 1, default 150: the queries of the one-to-many set),
    ``repeat`` (int >= 1, default 4: copies of each object to match), ``loss_weight``
    (> 0, default 1.0: factor on the set's losses)."""
    if cfg is None:
        return None
    cfg = dict(cfg)
    out = dict(num_queries=int(cfg.pop('num_queries', 150)),
               repeat=int(cfg.pop('repeat', 4)),
               loss_weight=float(cfg.pop('loss_weight', 1.0)))
    if cfg:
        raise ValueError(f'one_to_many: unknown keys {sorted(cfg)} (num_queries, repeat, '
                         'loss_weight)')
    if out['num_queries'] < 1:
        raise ValueError(f"one_to_many.num_queries must be >= 1, got {out['num_queries']}")
    if out['repeat'] < 1:
        raise ValueError(f"one_to_many.repeat must be >= 1, got {out['repeat']}")
    if not out['loss_weight'] > 0:
        raise ValueError(f"one_to_many.loss_weight must be > 0, got {out['loss_weight']}")
    return out


def hybrid_attn_mask(num_matching: int, num_extra: int, device=None) -> Tensor:
    """(Q, Q) bool self-attention mask, ``Q = num_matching + num_extra``, True =
    blocked: the one-to-one queries (first ``num_matching``) and the one-to-many
    queries (the rest) each attend within their own set only."""
    q = num_matching + num_extra
    mask = torch.zeros((q, q), dtype=torch.bool, device=device)
    mask[:num_matching, num_matching:] = True
    mask[num_matching:, :num_matching] = True
    return mask


def repeat_targets(gts: List[Dict[str, Tensor]], repeat: int) -> List[Dict[str, Tensor]]:
    """Per image, every per-object field of the encoded targets (the tensors with as
    many rows as ``labels``) repeated ``repeat`` times along the object axis (object
    ``j`` of copy ``r`` is row ``r * n + j``); other entries are kept as they are."""
    out = []
    for gt in gts:
        n = len(gt['labels'])
        rep = {}
        for key, value in gt.items():
            if isinstance(value, Tensor) and value.dim() > 0 and value.shape[0] == n:
                rep[key] = value.repeat((repeat,) + (1,) * (value.dim() - 1))
            else:
                rep[key] = value
        out.append(rep)
    return out

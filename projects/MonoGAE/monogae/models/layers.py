"""Transformer blocks of MonoGAE: visual encoder, ground cross-attention, decoder.

All tensors are batch-first: queries ``(B, Q, C)``, flattened multi-level features
``(B, sum_l H_l W_l, C)``.  Every multi-scale deformable attention is built through
mmdet3d's ``MODELS`` registry from a config whose default ``type`` is mmcv's
``'MultiScaleDeformableAttention'`` (reachable from mmdet3d's registry through its
parent, mmengine's root registry), so a config can switch all of them to e.g. the
plugin's ``'FastMultiScaleDeformableAttention'`` by name.
"""
import copy
from typing import List, Optional, Tuple

import torch
import torch.nn.functional as F
from mmcv.cnn import build_norm_layer
from mmcv.cnn.bricks.transformer import FFN
from mmdet.models.layers import SinePositionalEncoding
from mmdet.models.layers.transformer import (DeformableDetrTransformerEncoder,
                                             DetrTransformerEncoder,
                                             DetrTransformerEncoderLayer, inverse_sigmoid)
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule, ModuleList
from torch import Tensor, nn

__all__ = [
    'build_deformable_attention', 'DeformableEncoderLayer', 'VisualEncoder',
    'EfficientMultiheadAttention', 'GroundCrossAttention', 'GroundEncoder',
    'GroundGuidedDecoderLayer', 'GroundGuidedDecoder', 'references_to_boxes',
    'CachedSinePositionalEncoding'
]

DEFAULT_MSDA_TYPE = 'MultiScaleDeformableAttention'


class CachedSinePositionalEncoding(SinePositionalEncoding):
    """mmdet's ``SinePositionalEncoding`` whose result for an unpadded input
    (``mask=None``) is kept per input shape.

    Without a mask the encoding depends only on ``(B, H, W)``, device and dtype (the
    module has no parameters), and every training step of one input size asks for the
    same few maps: each is computed once, by mmdet's code at that shape (so bitwise
    the same), and reused.  Masked inputs are computed every time.  Results made under
    ``torch.inference_mode`` are kept apart from the others (inference tensors cannot
    enter autograd).  The returned tensor is shared: callers must not modify it in
    place.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._cache = {}

    def forward(self, mask: Optional[Tensor], input: Optional[Tensor] = None) -> Tensor:
        if mask is not None or input is None:
            return super().forward(mask, input)
        b, _, h, w = input.shape
        key = (b, h, w, input.device, torch.is_inference_mode_enabled())
        pos = self._cache.get(key)
        if pos is None:
            with torch.no_grad():
                pos = super().forward(None, input)
            self._cache[key] = pos
        return pos

    def __deepcopy__(self, memo):
        # a copy (mmengine's EMA, TTA wrappers) starts with an empty cache
        cls = self.__class__
        new = cls.__new__(cls)
        memo[id(self)] = new
        for k, v in self.__dict__.items():
            setattr(new, k, {} if k == '_cache' else copy.deepcopy(v, memo))
        return new


def build_deformable_attention(cfg: dict) -> nn.Module:
    """Build a (multi-scale deformable) attention from ``cfg`` through ``MODELS``.

    ``type`` defaults to mmcv's ``'MultiScaleDeformableAttention'`` and ``batch_first``
    is forced to True (all MonoGAE blocks are batch-first).
    """
    cfg = copy.deepcopy(dict(cfg))
    cfg.setdefault('type', DEFAULT_MSDA_TYPE)
    if cfg.get('batch_first', True) is not True:
        raise ValueError('MonoGAE attentions are batch-first; got batch_first=False')
    cfg['batch_first'] = True
    return MODELS.build(cfg)


class DeformableEncoderLayer(DetrTransformerEncoderLayer):
    """Deformable-DETR encoder layer (self-attention -> norm -> FFN -> norm) whose
    self-attention is built from the registry (see :func:`build_deformable_attention`)."""

    def _init_layers(self) -> None:
        self.self_attn = build_deformable_attention(self.self_attn_cfg)
        self.embed_dims = self.self_attn.embed_dims
        self.ffn = FFN(**self.ffn_cfg)
        self.norms = ModuleList(
            [build_norm_layer(self.norm_cfg, self.embed_dims)[1] for _ in range(2)])


@MODELS.register_module()
class VisualEncoder(DeformableDetrTransformerEncoder):
    """Visual encoder: ``num_layers`` x (multi-scale deformable self-attention + FFN).

    Args:
        num_layers (int): number of layers (paper: 3).
        layer_cfg (dict): ``self_attn_cfg`` (deformable attention; ``type`` optional),
            ``ffn_cfg``, ``norm_cfg`` of :class:`DeformableEncoderLayer`.

    ``forward(query (B, N, C), query_pos (B, N, C), key_padding_mask (B, N) bool or None,
    spatial_shapes (L, 2) long (h, w), level_start_index (L,), valid_ratios (B, L, 2))``
    returns the memory ``(B, N, C)``; ``N = sum_l h_l w_l``.
    """

    def _init_layers(self) -> None:
        self.layers = ModuleList(
            [DeformableEncoderLayer(**copy.deepcopy(self.layer_cfg))
             for _ in range(self.num_layers)])
        self.embed_dims = self.layers[0].embed_dims if self.num_layers else \
            self.layer_cfg.get('self_attn_cfg', {}).get('embed_dims', 256)


@MODELS.register_module()
class EfficientMultiheadAttention(BaseModule):
    """Batch-first multi-head attention with residual, computing the attention weights
    only when asked (otherwise PyTorch's fused scaled-dot-product kernel is used).

    Args:
        embed_dims (int), num_heads (int), attn_drop (float): dropout on the weights,
        proj_drop (float): dropout on the output before the residual,
        dropout (float, optional): sets both (mmcv ``MultiheadAttention`` style),
        keep_attn_weights (bool, optional): keep the per-head weights of each call in
            ``last_attn_weights`` (B, num_heads, Q, K), detached; None = only in eval mode.

    ``forward(query (B, Q, C), key (B, K, C), value (B, K, C), query_pos, key_pos,
    key_padding_mask (B, K) bool (True = ignore))`` returns ``query + attn`` (B, Q, C);
    ``key``/``value`` default to ``query`` (self-attention).
    """

    def __init__(self, embed_dims: int = 256, num_heads: int = 8, attn_drop: float = 0.0,
                 proj_drop: float = 0.0, dropout: Optional[float] = None,
                 batch_first: bool = True, keep_attn_weights: Optional[bool] = False,
                 init_cfg=None) -> None:
        super().__init__(init_cfg=init_cfg)
        if not batch_first:
            raise ValueError('EfficientMultiheadAttention is batch-first only')
        if dropout is not None:
            attn_drop = proj_drop = dropout
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=attn_drop,
                                          batch_first=True)
        self.proj_drop = nn.Dropout(proj_drop)
        self.keep_attn_weights = keep_attn_weights
        self.last_attn_weights: Optional[Tensor] = None

    def forward(self, query: Tensor, key: Optional[Tensor] = None,
                value: Optional[Tensor] = None, query_pos: Optional[Tensor] = None,
                key_pos: Optional[Tensor] = None, key_padding_mask: Optional[Tensor] = None,
                attn_mask: Optional[Tensor] = None, **kwargs) -> Tensor:
        """``attn_mask`` (Q, K) or (B, Q, K) bool, True = the query may not attend to
        that key (combined with ``key_padding_mask`` (B, K), True = padding)."""
        keep = (not self.training) if self.keep_attn_weights is None \
            else bool(self.keep_attn_weights)
        if key is None:
            key = query
        if value is None:
            value = key
        q = query if query_pos is None else query + query_pos
        k = key if key_pos is None else key + key_pos
        out, weights = self._attend(q, k, value, key_padding_mask, keep, attn_mask)
        self.last_attn_weights = weights.detach() if keep else None
        return query + self.proj_drop(out)

    def _attend(self, q: Tensor, k: Tensor, v: Tensor, key_padding_mask: Optional[Tensor],
                need_weights: bool, attn_mask: Optional[Tensor] = None
                ) -> Tuple[Tensor, Optional[Tensor]]:
        """Attention with ``self.attn``'s parameters, computed batch-first throughout.

        Same result as ``self.attn(q, k, v, ...)`` (checked in the tests), without its
        (L, B, C) transposes: under CPU bf16 autocast a projection of such a
        non-contiguous input is executed as a batched matmul over an expanded copy of
        the weight (an (L, C, C) tensor), ~10x slower than the projection itself.

        Returns the output (B, Q, C) and, if ``need_weights``, the per-head attention
        weights (B, heads, Q, K) (else None).
        """
        attn = self.attn
        b, nq, c = q.shape
        nk = k.shape[1]
        h = self.num_heads
        w_q, w_k, w_v = attn.in_proj_weight.chunk(3)
        b_q, b_k, b_v = attn.in_proj_bias.chunk(3)
        qh = F.linear(q, w_q, b_q).view(b, nq, h, c // h).transpose(1, 2)
        kh = F.linear(k, w_k, b_k).view(b, nk, h, c // h).transpose(1, 2)
        vh = F.linear(v, w_v, b_v).view(b, nk, h, c // h).transpose(1, 2)
        pad = None if key_padding_mask is None else \
            key_padding_mask.to(torch.bool).view(b, 1, 1, nk)  # True = ignore
        if attn_mask is not None:
            am = attn_mask.to(torch.bool)
            am = am.view(1, 1, nq, nk) if am.dim() == 2 else am.view(b, 1, nq, nk)
            pad = am if pad is None else (pad | am)
        drop = attn.dropout if self.training else 0.0
        weights = None
        if need_weights:
            logits = torch.matmul(qh, kh.transpose(-2, -1)) * (c // h) ** -0.5
            if pad is not None:
                logits = logits.masked_fill(pad, float('-inf'))
            weights = logits.softmax(-1)
            if drop > 0:
                weights = F.dropout(weights, p=drop)
            out = torch.matmul(weights, vh)
        else:
            # SDPA's boolean mask is True where attention is allowed
            out = F.scaled_dot_product_attention(qh, kh, vh,
                                                 attn_mask=None if pad is None else ~pad,
                                                 dropout_p=drop)
        out = out.transpose(1, 2).reshape(b, nq, c)
        return attn.out_proj(out), weights


@MODELS.register_module()
class GroundCrossAttention(EfficientMultiheadAttention):
    """Standard multi-head attention from object queries to ground embeddings
    (:class:`EfficientMultiheadAttention` whose weights are kept in eval mode by
    default, for visualisation: ``last_attn_weights`` (B, num_heads, Q, K))."""

    def __init__(self, *args, keep_attn_weights: Optional[bool] = None, **kwargs) -> None:
        super().__init__(*args, keep_attn_weights=keep_attn_weights, **kwargs)


class SelfAttentionEncoderLayer(DetrTransformerEncoderLayer):
    """DETR encoder layer (self-attention -> norm -> FFN -> norm) on
    :class:`EfficientMultiheadAttention` (fused attention kernel, no weights)."""

    def _init_layers(self) -> None:
        self.self_attn = EfficientMultiheadAttention(**self.self_attn_cfg)
        self.embed_dims = self.self_attn.embed_dims
        self.ffn = FFN(**self.ffn_cfg)
        self.norms = ModuleList(
            [build_norm_layer(self.norm_cfg, self.embed_dims)[1] for _ in range(2)])


@MODELS.register_module()
class GroundEncoder(DetrTransformerEncoder):
    """Ground encoder: ``num_layers`` x (multi-head self-attention + FFN).

    ``forward(query (B, K, C), query_pos (B, K, C), key_padding_mask (B, K) or None)``
    -> (B, K, C).
    """

    def _init_layers(self) -> None:
        self.layers = ModuleList(
            [SelfAttentionEncoderLayer(**copy.deepcopy(self.layer_cfg))
             for _ in range(self.num_layers)])
        self.embed_dims = self.layers[0].embed_dims if self.num_layers else \
            self.layer_cfg.get('self_attn_cfg', {}).get('embed_dims', 256)


class GroundGuidedDecoderLayer(BaseModule):
    """One MonoGAE decoder layer (post-norm, as Deformable DETR):

    ground cross-attention -> norm -> self-attention -> norm -> visual deformable
    cross-attention -> norm -> FFN -> norm.  The ground cross-attention (and its norm)
    exists only when ``with_ground_attn``.
    """

    def __init__(self, ground_attn_cfg: dict = dict(embed_dims=256, num_heads=8),
                 self_attn_cfg: dict = dict(embed_dims=256, num_heads=8, dropout=0.0),
                 cross_attn_cfg: dict = dict(embed_dims=256, num_levels=4),
                 ffn_cfg: dict = dict(embed_dims=256, feedforward_channels=1024,
                                      ffn_drop=0.0),
                 norm_cfg: dict = dict(type='LN'), with_ground_attn: bool = True,
                 init_cfg=None) -> None:
        super().__init__(init_cfg=init_cfg)
        self.with_ground_attn = with_ground_attn
        if with_ground_attn:
            self.ground_attn = GroundCrossAttention(**ground_attn_cfg)
        self.self_attn = EfficientMultiheadAttention(**self_attn_cfg)
        self.cross_attn = build_deformable_attention(cross_attn_cfg)
        self.embed_dims = self.self_attn.embed_dims
        self.ffn = FFN(**ffn_cfg)
        self.norms = ModuleList([
            build_norm_layer(norm_cfg, self.embed_dims)[1]
            for _ in range(4 if with_ground_attn else 3)
        ])

    def forward(self, query: Tensor, query_pos: Tensor, value: Tensor,
                key_padding_mask: Optional[Tensor], reference_points: Tensor,
                spatial_shapes: Tensor, level_start_index: Tensor,
                ground_embed: Optional[Tensor] = None, ground_pos: Optional[Tensor] = None,
                ground_mask: Optional[Tensor] = None,
                self_attn_mask: Optional[Tensor] = None) -> Tensor:
        """query, query_pos (B, Q, C); value (B, N, C); reference_points
        (B, Q, L, 2|4) normalised (already multiplied by the valid ratios);
        ground_embed, ground_pos (B, K, C); ground_mask (B, K) bool;
        ``self_attn_mask`` (Q, Q) or (B, Q, Q) bool, True = blocked (query
        denoising's groups) -> (B, Q, C)."""
        norms = iter(self.norms)
        if self.with_ground_attn:
            if ground_embed is None:
                raise ValueError('GroundGuidedDecoderLayer: with_ground_attn=True needs '
                                 'ground_embed (the GroundFeatureModule output)')
            query = self.ground_attn(query, ground_embed, ground_embed, query_pos=query_pos,
                                     key_pos=ground_pos, key_padding_mask=ground_mask)
            query = next(norms)(query)
        query = self.self_attn(query=query, key=query, value=query, query_pos=query_pos,
                               key_pos=query_pos, attn_mask=self_attn_mask)
        query = next(norms)(query)
        query = self.cross_attn(query=query, value=value, query_pos=query_pos,
                                key_padding_mask=key_padding_mask,
                                reference_points=reference_points,
                                spatial_shapes=spatial_shapes,
                                level_start_index=level_start_index)
        query = next(norms)(query)
        query = self.ffn(query)
        return next(norms)(query)


def references_to_boxes(center: Tensor, lrtb: Tensor) -> Tensor:
    """Reference boxes (cx, cy, w, h) for deformable attention from a projected
    centre (..., 2) and (l, r, t, b) extents (..., 4), all normalised."""
    cx = center[..., 0] + (lrtb[..., 1] - lrtb[..., 0]) / 2
    cy = center[..., 1] + (lrtb[..., 3] - lrtb[..., 2]) / 2
    return torch.stack([cx, cy, lrtb[..., 0] + lrtb[..., 1], lrtb[..., 2] + lrtb[..., 3]], -1)


@MODELS.register_module()
class GroundGuidedDecoder(BaseModule):
    """Ground-guided decoder: ``num_layers`` x :class:`GroundGuidedDecoderLayer` with
    iterative reference refinement.

    Args:
        num_layers (int): paper: 3.
        layer_cfg (dict): kwargs of :class:`GroundGuidedDecoderLayer`.

    References: the initial reference is the normalised projected centre (B, Q, 2).
    When ``reg_branches`` are given (one per layer, outputting 6 values
    ``(du, dv, l, r, t, b)`` logits), layer i refines the centre to
    ``sigmoid(du, dv + inverse_sigmoid(ref))`` and the next layer's deformable
    cross-attention uses the box around it (:func:`references_to_boxes`); the
    refined references are detached between layers (Deformable DETR).  With
    ``lrtb_residual`` (the head's ``refine_proposals``) the extent logits are residuals
    on ``inverse_sigmoid(reference_lrtb)``.  ``self_attn_mask`` (Q, Q) or (B, Q, Q)
    bool (True = blocked) goes to every layer's self-attention (query denoising: the
    matching queries must not see the noised ground truth).

    ``forward`` returns ``(hidden_states (num_layers, B, Q, C), references
    (num_layers + 1, B, Q, 2))``: ``references[i]`` is the centre reference that
    layer ``i``'s prediction is relative to.
    """

    def __init__(self, num_layers: int = 3, layer_cfg: dict = dict(),
                 init_cfg=None) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_layers < 1:
            raise ValueError(f'GroundGuidedDecoder needs num_layers >= 1, got {num_layers}')
        self.num_layers = num_layers
        self.layers = ModuleList([
            GroundGuidedDecoderLayer(**copy.deepcopy(layer_cfg)) for _ in range(num_layers)
        ])
        self.embed_dims = self.layers[0].embed_dims
        self.with_ground_attn = self.layers[0].with_ground_attn

    def forward(self, query: Tensor, query_pos: Tensor, value: Tensor,
                key_padding_mask: Optional[Tensor], reference_points: Tensor,
                spatial_shapes: Tensor, level_start_index: Tensor, valid_ratios: Tensor,
                ground_embed: Optional[Tensor] = None, ground_pos: Optional[Tensor] = None,
                ground_mask: Optional[Tensor] = None,
                reg_branches: Optional[nn.ModuleList] = None,
                reference_lrtb: Optional[Tensor] = None,
                lrtb_residual: bool = False,
                self_attn_mask: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        if reference_points.shape[-1] != 2:
            raise ValueError('GroundGuidedDecoder: initial reference_points must be '
                             f'(B, Q, 2), got {tuple(reference_points.shape)}')
        ref_center = reference_points
        # optional initial extents (B, Q, 4) (query selection): box references from
        # the first layer on
        ref_lrtb = reference_lrtb
        hidden: List[Tensor] = []
        refs: List[Tensor] = [ref_center]
        for i, layer in enumerate(self.layers):
            if ref_lrtb is None:
                ref_input = ref_center[:, :, None] * valid_ratios[:, None]
            else:
                boxes = references_to_boxes(ref_center, ref_lrtb)
                ref_input = boxes[:, :, None] * torch.cat([valid_ratios, valid_ratios],
                                                          -1)[:, None]
            query = layer(query, query_pos, value, key_padding_mask, ref_input,
                          spatial_shapes, level_start_index, ground_embed=ground_embed,
                          ground_pos=ground_pos, ground_mask=ground_mask,
                          self_attn_mask=self_attn_mask)
            if reg_branches is not None:
                tmp = reg_branches[i](query)
                ref_center = (tmp[..., :2] + inverse_sigmoid(ref_center)).sigmoid().detach()
                lrtb_logit = tmp[..., 2:6]
                if lrtb_residual:
                    # extents relative to the initial (selected) ones, as the head
                    # predicts them with refine_proposals
                    lrtb_logit = lrtb_logit + inverse_sigmoid(reference_lrtb)
                ref_lrtb = lrtb_logit.sigmoid().detach()
            hidden.append(query)
            refs.append(ref_center)
        return torch.stack(hidden), torch.stack(refs)

    def ground_attn_weights(self) -> Optional[List[Optional[Tensor]]]:
        """Per layer the last ground cross-attention weights (B, heads, Q, K), or None
        when the decoder has no ground cross-attention."""
        if not self.with_ground_attn:
            return None
        return [layer.ground_attn.last_attn_weights for layer in self.layers]

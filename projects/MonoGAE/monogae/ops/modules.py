"""Drop-in replacement of mmcv's ``MultiScaleDeformableAttention`` with the fast CPU kernel.

``FastMultiScaleDeformableAttention`` subclasses mmcv's module: same constructor
arguments, same parameters (``sampling_offsets``, ``attention_weights``,
``value_proj``, ``output_proj``) and initialisation, same ``forward`` signature, so
state dicts interchange in both directions.  Only the sampling step differs: CPU
tensors go through :func:`monogae.ops.msda.ms_deform_attn_cpu`, CUDA tensors through
mmcv's compiled CUDA op (as mmcv does), anything else through mmcv's fallback.

:func:`patch_mmcv_msda` makes mmcv's own class use the same forward, so modules that
are built with mmcv's type directly (mmdet's ``DeformableDetrTransformerEncoderLayer``
instantiates ``mmcv.ops.MultiScaleDeformableAttention`` without the registry) also get
the fast kernel.  ``import monogae`` calls it once (see ``monogae/ops/__init__.py``;
opt out with ``MONOGAE_PATCH_MMCV_MSDA=0``).
"""
from __future__ import annotations

import warnings
from typing import Optional

import torch
from mmcv.ops.multi_scale_deform_attn import MultiScaleDeformableAttention
from mmdet3d.registry import MODELS
from torch import Tensor

from .msda import multi_scale_deformable_attn_fast

__all__ = ['FastMultiScaleDeformableAttention', 'patch_mmcv_msda', 'unpatch_mmcv_msda',
           'is_mmcv_msda_patched', 'msda_sampling_locations']


def msda_sampling_locations(reference_points: Tensor, sampling_offsets: Tensor,
                            spatial_shapes: Tensor, num_points: int) -> Tensor:
    """Normalised sampling locations, exactly as mmcv's module computes them.

    Args:
        reference_points: ``(bs, nq, L, 2)`` normalised ``(x, y)``, or ``(bs, nq, L, 4)``
            reference boxes ``(cx, cy, w, h)``.
        sampling_offsets: ``(bs, nq, heads, L, P, 2)`` offsets in pixels of each level
            (2-d references) or in units of half the box size / P (4-d references).
        spatial_shapes: ``(L, 2)`` integer ``(H_l, W_l)``.

    Returns:
        ``(bs, nq, heads, L, P, 2)`` normalised ``(x, y)``.
    """
    if reference_points.shape[-1] == 2:
        normalizer = torch.stack([spatial_shapes[..., 1], spatial_shapes[..., 0]], -1)
        # ref + off / norm in one pass (bit-identical to the two-op form, ~2x faster)
        return torch.addcdiv(reference_points[:, :, None, :, None, :], sampling_offsets,
                             normalizer[None, None, None, :, None, :].to(sampling_offsets))
    if reference_points.shape[-1] == 4:
        return (reference_points[:, :, None, :, None, :2]
                + sampling_offsets / num_points
                * reference_points[:, :, None, :, None, 2:] * 0.5)
    raise ValueError('reference_points: last dim must be 2 or 4, got '
                     f'{reference_points.shape[-1]}')


def _fast_forward(self: MultiScaleDeformableAttention,
                  query: Tensor,
                  key: Optional[Tensor] = None,
                  value: Optional[Tensor] = None,
                  identity: Optional[Tensor] = None,
                  query_pos: Optional[Tensor] = None,
                  key_padding_mask: Optional[Tensor] = None,
                  reference_points: Optional[Tensor] = None,
                  spatial_shapes: Optional[Tensor] = None,
                  level_start_index: Optional[Tensor] = None,
                  **kwargs) -> Tensor:
    """Forward of mmcv's ``MultiScaleDeformableAttention`` with the dispatching kernel.

    Same arguments and result as mmcv's forward: ``query`` ``(nq, bs, C)`` (or
    ``(bs, nq, C)`` with ``batch_first``), ``value`` likewise with ``num_value`` keys,
    ``key_padding_mask`` ``(bs, num_value)`` True at padded keys, ``reference_points``
    ``(bs, nq, L, 2|4)``, ``spatial_shapes`` ``(L, 2)``, ``level_start_index``
    ``(L,)``.  Returns the same layout as ``query``: ``dropout(output) + identity``.
    ``key`` is unused (as in mmcv); the deprecated name ``residual`` is accepted.
    """
    if 'residual' in kwargs:
        if identity is not None:
            raise ValueError('pass either identity or the deprecated residual, not both')
        warnings.warn('"residual" is deprecated in MultiScaleDeformableAttention, use '
                      '"identity" instead', DeprecationWarning)
        identity = kwargs.pop('residual')
    if reference_points is None or spatial_shapes is None:
        raise ValueError('MultiScaleDeformableAttention needs reference_points and '
                         'spatial_shapes')
    if value is None:
        value = query
    if identity is None:
        identity = query
    if query_pos is not None:
        query = query + query_pos
    if not self.batch_first:
        query = query.permute(1, 0, 2)
        value = value.permute(1, 0, 2)

    bs, num_query, _ = query.shape
    _, num_value, _ = value.shape
    expected = int((spatial_shapes[:, 0] * spatial_shapes[:, 1]).sum())
    if expected != num_value:
        raise ValueError(f'spatial_shapes: sum of H*W = {expected} does not match the '
                         f'number of values {num_value}')

    after = getattr(self, 'project_after_sampling', False)
    if after:  # sample the keys themselves (and a ones channel for the bias), see below
        value = torch.cat([value, value.new_ones(bs, num_value, 1)], -1)
    else:
        value = self.value_proj(value)
    if key_padding_mask is not None:
        value = value.masked_fill(key_padding_mask[..., None], 0.0)
    if after:  # one shared 'head' of C + 1 channels, each head's points its own query
        value = value.view(bs, num_value, 1, -1)
    else:
        value = value.view(bs, num_value, self.num_heads, -1)
    sampling_offsets = self.sampling_offsets(query).view(
        bs, num_query, self.num_heads, self.num_levels, self.num_points, 2)
    attention_weights = self.attention_weights(query).view(
        bs, num_query, self.num_heads, self.num_levels * self.num_points)
    attention_weights = attention_weights.softmax(-1).view(
        bs, num_query, self.num_heads, self.num_levels, self.num_points)
    sampling_locations = msda_sampling_locations(reference_points, sampling_offsets,
                                                 spatial_shapes, self.num_points)
    if level_start_index is None:
        sizes = spatial_shapes[:, 0] * spatial_shapes[:, 1]
        level_start_index = torch.cat([sizes.new_zeros(1), sizes.cumsum(0)[:-1]])
    if after:
        sampling_locations = sampling_locations.reshape(
            bs, num_query * self.num_heads, 1, self.num_levels, self.num_points, 2)
        attention_weights = attention_weights.reshape(
            bs, num_query * self.num_heads, 1, self.num_levels, self.num_points)
    output = multi_scale_deformable_attn_fast(value, spatial_shapes, level_start_index,
                                              sampling_locations, attention_weights,
                                              self.im2col_step)
    if after:
        output = _project_sampled(self.value_proj, output, self.num_heads)
    output = self.output_proj(output)
    if not self.batch_first:
        output = output.permute(1, 0, 2)
    return self.dropout(output) + identity


def _project_sampled(value_proj: torch.nn.Linear, sampled: Tensor, num_heads: int) -> Tensor:
    """Each head's slice of ``value_proj`` applied to what that head sampled.

    ``sampled`` ``(bs, nq * heads, C + 1)`` (or ``(bs, nq, heads * (C + 1))``): per
    head, the attention-weighted bilinear samples of the keys ``(C)`` and of a ones
    channel (the total weight of the in-bounds sampling corners, which scales the bias
    exactly as sampling projected values does).  Returns ``(bs, nq, C_out)``,
    ``C_out = value_proj.out_features``.
    """
    c_in = value_proj.in_features
    bs = sampled.shape[0]
    y = sampled.reshape(bs, -1, num_heads, c_in + 1)
    nq = y.shape[1]
    w = value_proj.weight.view(num_heads, -1, c_in)  # (heads, C_out / heads, C)
    out = torch.einsum('bqhc,hdc->bqhd', y[..., :c_in], w)
    if value_proj.bias is not None:
        out = out + y[..., c_in:] * value_proj.bias.view(num_heads, -1)
    return out.reshape(bs, nq, -1)


@MODELS.register_module()
class FastMultiScaleDeformableAttention(MultiScaleDeformableAttention):
    """mmcv's ``MultiScaleDeformableAttention`` with the fast CPU kernel.

    Constructor arguments, parameters, initialisation and ``forward`` signature are
    mmcv's (``embed_dims=256, num_heads=8, num_levels=4, num_points=4,
    im2col_step=64, dropout=0.1, batch_first=False, norm_cfg=None, init_cfg=None,
    value_proj_ratio=1.0``); see :func:`_fast_forward` for the forward contract.

    ``project_after_sampling=True`` (new; default False) gives the same result with the
    linear ``value_proj`` moved behind the sampling: each head samples the keys
    themselves and projects its ``num_levels * num_points``-point mean once, instead
    of every key being projected first (bilinear sampling and the attention weights are
    linear; a ones channel carries the bias through the border corners).  It saves the
    projection of all keys where the queries are few and the keys many (a decoder's
    cross-attention: 50 queries over the 5115 keys of five levels at 320x192) and
    costs more where every key is a query (an encoder); the sampling moves
    ``heads x`` more channels.  Needs ``value_proj_ratio=1``.
    """

    def __init__(self, *args, project_after_sampling: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.project_after_sampling = bool(project_after_sampling)
        if self.project_after_sampling and \
                self.value_proj.out_features != self.value_proj.in_features:
            raise ValueError('FastMultiScaleDeformableAttention(project_after_sampling=True) '
                             'needs value_proj_ratio=1')

    forward = _fast_forward


_fast_forward._monogae_fast = True  # type: ignore[attr-defined]
# mmcv's forward, kept on the class so that a re-import of this module cannot
# mistake an already patched forward for the original.
if not hasattr(MultiScaleDeformableAttention, '_monogae_original_forward'):
    MultiScaleDeformableAttention._monogae_original_forward = \
        MultiScaleDeformableAttention.forward
_ORIGINAL_FORWARD = MultiScaleDeformableAttention._monogae_original_forward


def is_mmcv_msda_patched() -> bool:
    """True while mmcv's ``MultiScaleDeformableAttention.forward`` is the fast one."""
    return bool(getattr(MultiScaleDeformableAttention.forward, '_monogae_fast', False))


def patch_mmcv_msda() -> bool:
    """Make mmcv's ``MultiScaleDeformableAttention.forward`` use the fast kernel.

    Idempotent; returns True if this call changed the class.  Affects every instance,
    existing or future, of mmcv's class (not subclasses that override ``forward``).
    Results are those of mmcv's fallback within float32 rounding on CPU and unchanged
    on CUDA (mmcv's CUDA op is still used).  mmcv's function
    ``multi_scale_deformable_attn_pytorch`` itself is left untouched, so it stays
    available as the reference.  Undo with :func:`unpatch_mmcv_msda`.
    """
    if is_mmcv_msda_patched():
        return False
    MultiScaleDeformableAttention.forward = _fast_forward
    return True


def unpatch_mmcv_msda() -> bool:
    """Restore mmcv's original forward; returns True if this call changed the class."""
    if not is_mmcv_msda_patched():
        return False
    MultiScaleDeformableAttention.forward = _ORIGINAL_FORWARD
    return True


def mmcv_original_forward():
    """mmcv's unpatched ``MultiScaleDeformableAttention.forward`` (for comparisons)."""
    return _ORIGINAL_FORWARD

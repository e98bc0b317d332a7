"""Fast CPU multi-scale deformable attention (functional form).

Same maths as mmcv's CPU fallback ``multi_scale_deformable_attn_pytorch`` (per level
``F.grid_sample(mode='bilinear', padding_mode='zeros', align_corners=False)``
followed by the attention-weighted sum), but all levels, points and corners of a
query are sampled and summed in one pass, without the ``(bs*heads, C, Q, L*P)``
intermediate and its copies, and with a hand-written backward:

* ``ext`` backend: the compiled kernel of ``csrc/msda_cpu.cpp`` (see
  :mod:`monogae.ops._ext_loader`), parallel over queries (forward) and over
  ``(batch, head)`` pairs (backward, so the ``grad_value`` scatter needs no atomics);
* ``torch`` backend: a pure-PyTorch version (flat-index gather of the four corners
  of all levels at once, ``bmm`` for the weighted sum, ``index_add_`` for
  ``grad_value``), chunked over queries to bound memory.  Explicit choice only: on
  2 busy cores it measured slower than mmcv's ``grid_sample``-based fallback, so
  without a compiler ``auto`` uses mmcv's fallback.

Argument layout (mmcv's ``MultiScaleDeformableAttnFunction``):

* ``value``: ``(bs, num_keys, num_heads, head_dims)``, ``num_keys = sum_l H_l W_l``
  (level-major, row-major inside a level);
* ``spatial_shapes``: ``(num_levels, 2)`` integer tensor of ``(H_l, W_l)``;
* ``level_start_index``: ``(num_levels,)``, ``[0, H_0 W_0, H_0 W_0 + H_1 W_1, ...]``;
* ``sampling_locations``: ``(bs, num_queries, num_heads, num_levels, num_points, 2)``,
  normalised ``(x, y)``: ``(0, 0)`` is the top-left corner of the map and ``(1, 1)``
  its bottom-right corner (pixel centres at ``(i + 0.5) / W``); samples outside read
  zeros, non-finite ones contribute nothing;
* ``attention_weights``: ``(bs, num_queries, num_heads, num_levels, num_points)``.

Returns ``(bs, num_queries, num_heads * head_dims)``.

Backend choice: ``MONOGAE_MSDA_BACKEND`` = ``auto`` (default: ``ext`` when it
builds, else ``mmcv``), ``ext``, ``torch`` or ``mmcv`` (mmcv's fallback), or
:func:`set_msda_backend`.
"""
from __future__ import annotations

import os
from typing import Optional, Tuple

import torch
from torch import Tensor
from torch.autograd.function import Function, once_differentiable

from . import _ext_loader

__all__ = [
    'ms_deform_attn_cpu', 'ms_deform_attn_ext', 'ms_deform_attn_torch',
    'multi_scale_deformable_attn_fast',
    'mmcv_msda_reference', 'set_msda_backend', 'get_msda_backend', 'msda_backend_info',
    'grid_sample_uses_fma',
]

_BACKENDS = ('auto', 'ext', 'torch', 'mmcv')
_backend_override: Optional[str] = None


def set_msda_backend(name: Optional[str]) -> None:
    """Force the CPU backend (``auto``, ``ext``, ``torch``, ``mmcv``); None resets it.

    ``ext`` raises at call time if the compiled kernel cannot be built.
    """
    global _backend_override
    if name is not None and name not in _BACKENDS:
        raise ValueError(f'unknown MSDA backend {name!r}; expected one of {_BACKENDS}')
    _backend_override = name


def _requested_backend() -> str:
    if _backend_override is not None:
        return _backend_override
    name = os.environ.get('MONOGAE_MSDA_BACKEND', 'auto').strip().lower() or 'auto'
    if name not in _BACKENDS:
        raise ValueError(f'MONOGAE_MSDA_BACKEND={name!r}: expected one of {_BACKENDS}')
    return name


def get_msda_backend() -> str:
    """The CPU backend actually used now: ``ext``, ``torch`` or ``mmcv``."""
    name = _requested_backend()
    if name == 'auto':
        return 'ext' if _ext_loader.load_kernel() is not None else 'mmcv'
    if name == 'ext' and _ext_loader.load_kernel() is None:
        raise RuntimeError('MSDA backend "ext" requested but the compiled kernel is '
                           f'unavailable: {_ext_loader.kernel_error()}')
    return name


def msda_backend_info() -> dict:
    """Backend in use, compiled-library path and build error (for benchmarks/logs)."""
    backend = get_msda_backend()
    return dict(backend=backend, requested=_requested_backend(),
                library=str(_ext_loader.kernel_path() or ''),
                build_error=_ext_loader.kernel_error(), threads=torch.get_num_threads(),
                fused_coords=grid_sample_uses_fma())


def mmcv_msda_reference(value: Tensor, spatial_shapes: Tensor, level_start_index: Tensor,
                        sampling_locations: Tensor, attention_weights: Tensor) -> Tensor:
    """mmcv's CPU fallback with this module's argument layout (the reference)."""
    from mmcv.ops.multi_scale_deform_attn import multi_scale_deformable_attn_pytorch
    return multi_scale_deformable_attn_pytorch(value, spatial_shapes, sampling_locations,
                                               attention_weights)


# ---------------------------------------------------------------------------
# input checks
def _check_inputs(value: Tensor, spatial_shapes: Tensor, level_start_index: Tensor,
                  sampling_locations: Tensor, attention_weights: Tensor
                  ) -> Tuple[Tensor, Tensor]:
    """Validate shapes; returns ``(shapes, starts)`` as contiguous CPU int64 tensors."""
    if value.dim() != 4:
        raise ValueError(f'value: expected (bs, num_keys, num_heads, head_dims), '
                         f'got shape {tuple(value.shape)}')
    if sampling_locations.dim() != 6 or sampling_locations.shape[-1] != 2:
        raise ValueError('sampling_locations: expected (bs, num_queries, num_heads, '
                         f'num_levels, num_points, 2), got {tuple(sampling_locations.shape)}')
    bs, nk, nh, _ = value.shape
    _, nq, _, nl, npt, _ = sampling_locations.shape
    if sampling_locations.shape[0] != bs or sampling_locations.shape[2] != nh:
        raise ValueError(f'sampling_locations: batch/heads {tuple(sampling_locations.shape)} '
                         f'do not match value {tuple(value.shape)}')
    if tuple(attention_weights.shape) != (bs, nq, nh, nl, npt):
        raise ValueError(f'attention_weights: expected {(bs, nq, nh, nl, npt)}, '
                         f'got {tuple(attention_weights.shape)}')
    if spatial_shapes.dim() != 2 or tuple(spatial_shapes.shape) != (nl, 2):
        raise ValueError(f'spatial_shapes: expected ({nl}, 2), got '
                         f'{tuple(spatial_shapes.shape)}')
    if spatial_shapes.is_floating_point():
        raise ValueError('spatial_shapes: expected an integer tensor, got '
                         f'{spatial_shapes.dtype}')
    shapes = spatial_shapes.detach().to('cpu', torch.int64).contiguous()
    if bool((shapes <= 0).any()):
        raise ValueError(f'spatial_shapes: sizes must be positive, got {shapes.tolist()}')
    sizes = shapes[:, 0] * shapes[:, 1]
    if int(sizes.sum()) != nk:
        raise ValueError(f'spatial_shapes: sum of H*W = {int(sizes.sum())} does not match '
                         f'value.shape[1] = {nk}')
    starts = torch.zeros(nl, dtype=torch.int64)
    if nl > 1:
        starts[1:] = torch.cumsum(sizes, 0)[:-1]
    if level_start_index is not None:
        given = level_start_index.detach().to('cpu', torch.int64).reshape(-1)
        if given.numel() != nl or not torch.equal(given, starts):
            raise ValueError(f'level_start_index: expected {starts.tolist()} for '
                             f'spatial_shapes {shapes.tolist()}, got {given.tolist()}')
    return shapes, starts


_FUSED_COORDS: Optional[bool] = None


def grid_sample_uses_fma() -> bool:
    """Whether this torch's CPU ``grid_sample`` unnormalises with a fused multiply-add.

    ATen computes ``x = (grid + 1) * (W / 2) - 0.5``; its vectorised kernels built for
    AVX2/AVX-512 contract that into one FMA (one rounding), the scalar build does not.
    The two differ in the last bit of ``x`` for about 1 % of the samples, which moves
    results by ~1e-5 at 100-pixel-wide maps (and flips ``floor(x)`` near integers), so
    the kernels copy whichever the installed torch does.  Probed once: a map whose
    odd columns are 1 and even columns 0 makes ``grid_sample`` return the exact
    fractional part of ``x`` (or one minus it).
    """
    global _FUSED_COORDS
    if _FUSED_COORDS is None:
        import torch.nn.functional as F
        w = 116
        gen = torch.Generator().manual_seed(0)
        loc = torch.rand(8192, generator=gen) * 0.9 + 0.05
        g = loc * 2 - 1
        img = (torch.arange(w) % 2).float().view(1, 1, 1, w).expand(1, 1, 4, w).contiguous()
        grid = torch.stack([g, torch.full_like(g, -0.75)], -1).view(1, 1, -1, 2)  # row 0
        out = F.grid_sample(img, grid, mode='bilinear', padding_mode='zeros',
                            align_corners=False).view(-1).double()
        half = w / 2
        x_plain = (g + 1) * half - 0.5
        x_fused = ((g + 1).double() * half - 0.5).float()

        def mismatches(x):
            x0 = x.floor()
            frac = (x - x0).double()
            pred = torch.where(x0.long() % 2 == 0, frac, 1 - frac)
            return int((pred != out).sum())

        _FUSED_COORDS = mismatches(x_fused) <= mismatches(x_plain)
    return _FUSED_COORDS


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def _ptr(t: Optional[Tensor]) -> Optional[int]:
    return None if t is None else t.data_ptr()


# ---------------------------------------------------------------------------
# compiled kernel
class _ExtMSDAFunction(Function):
    """Autograd wrapper of the compiled kernel (float32 / float64 contiguous CPU)."""

    @staticmethod
    def forward(ctx, value, shapes, starts, loc, attn):
        lib = _ext_loader.load_kernel()
        bs, nk, nh, hd = value.shape
        _, nq, _, nl, npt, _ = loc.shape
        value, loc, attn = value.contiguous(), loc.contiguous(), attn.contiguous()
        out = value.new_empty((bs, nq, nh, hd))
        sfx = 'f32' if value.dtype == torch.float32 else 'f64'
        flags = int(grid_sample_uses_fma())
        args = (value.data_ptr(), shapes.data_ptr(), starts.data_ptr(), loc.data_ptr(),
                attn.data_ptr(), out.data_ptr(), bs, nk, nh, hd, nq, nl, npt, flags)
        _ext_loader.run_kernel(lib, 'forward', sfx, args, bs * nq)
        ctx.save_for_backward(value, shapes, starts, loc, attn)
        return out.view(bs, nq, nh * hd)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        value, shapes, starts, loc, attn = ctx.saved_tensors
        need_v, _, _, need_loc, need_attn = ctx.needs_input_grad
        bs, nk, nh, hd = value.shape
        _, nq, _, nl, npt, _ = loc.shape
        grad_value = torch.zeros_like(value) if need_v else None
        grad_loc = torch.empty_like(loc) if need_loc else None
        grad_attn = torch.empty_like(attn) if need_attn else None
        if need_v or need_loc or need_attn:
            grad_out = grad_out.contiguous().to(value.dtype)
            lib = _ext_loader.load_kernel()
            sfx = 'f32' if value.dtype == torch.float32 else 'f64'
            args = (value.data_ptr(), shapes.data_ptr(), starts.data_ptr(), loc.data_ptr(),
                    attn.data_ptr(), grad_out.data_ptr(), _ptr(grad_value), _ptr(grad_loc),
                    _ptr(grad_attn), bs, nk, nh, hd, nq, nl, npt, int(grid_sample_uses_fma()))
            _ext_loader.run_kernel(lib, 'backward', sfx, args, bs * nh)
        return grad_value, None, None, grad_loc, grad_attn


# ---------------------------------------------------------------------------
# pure PyTorch kernel
_TORCH_CHUNK_ELEMS = 1 << 24  # gathered elements per chunk (64 MiB in float32)


def _corner_terms(loc: Tensor, shapes: Tensor, starts: Tensor, rows: Tensor, nq: int,
                  nk: int, nh: int):
    """Bilinear corners of every sample of a chunk.

    Args:
        loc: ``(N, L, P, 2)`` normalised locations of N rows ``(b, q, h)``.
        shapes, starts: ``(L, 2)`` / ``(L,)`` int64 on ``loc``'s device.
        rows: ``(N,)`` int64 flat row index ``(b * nq + q) * nh + h`` of each row.

    Returns:
        idx ``(N, L, P, 4)`` int64 rows of ``value.view(bs*num_keys*num_heads, D)``
        (invalid corners point at row 0), wgt ``(N, L, P, 4)`` bilinear weights with
        invalid corners zeroed, valid ``(N, L, P, 4)`` bool, and ``(s, n, e, w)``
        ``(N, L, P)`` distances used by the location gradient, plus ``(H_l, W_l)``
        as ``(1, L, 1)`` float tensors.
    """
    dtype = loc.dtype
    hl = shapes[:, 0].to(dtype).view(1, -1, 1)
    wl = shapes[:, 1].to(dtype).view(1, -1, 1)
    gx1 = (loc[..., 0] * 2 - 1) + 1
    gy1 = (loc[..., 1] * 2 - 1) + 1
    if dtype == torch.float32 and grid_sample_uses_fma():
        # one rounding of the multiply-subtract, as a fused multiply-add: the float32
        # product is exact in float64
        x = (gx1.double() * (wl.double() / 2) - 0.5).float()
        y = (gy1.double() * (hl.double() / 2) - 0.5).float()
    else:
        x = gx1 * (wl / 2) - 0.5
        y = gy1 * (hl / 2) - 0.5
    finite = torch.isfinite(x) & torch.isfinite(y)
    x = torch.where(finite, x, torch.full_like(x, -8.0)).clamp(-8.0, 1e7)
    y = torch.where(finite, y, torch.full_like(y, -8.0)).clamp(-8.0, 1e7)
    xf, yf = x.floor(), y.floor()
    w = x - xf
    e = 1 - w
    n = y - yf
    s = 1 - n
    wgt = torch.stack([s * e, s * w, n * e, n * w], -1)
    x0, y0 = xf.long(), yf.long()
    wli = shapes[:, 1].view(1, -1, 1)
    hli = shapes[:, 0].view(1, -1, 1)
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], -1)
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], -1)
    valid = ((xs >= 0) & (xs < wli[..., None]) & (ys >= 0) & (ys < hli[..., None])
             & finite[..., None])
    key = starts.view(1, -1, 1, 1) + ys * wli[..., None] + xs
    h = (rows % nh).view(-1, 1, 1, 1)
    row0 = (rows // (nq * nh)) * nk
    idx = (row0.view(-1, 1, 1, 1) + key) * nh + h
    idx = torch.where(valid, idx, torch.zeros_like(idx))
    wgt = wgt * valid
    return idx, wgt, valid, (s, n, e, w), (hl, wl)


def _torch_rows_per_chunk(nl: int, npt: int, hd: int) -> int:
    return max(1, _TORCH_CHUNK_ELEMS // max(1, nl * npt * 4 * hd))


class _TorchMSDAFunction(Function):
    """Pure-PyTorch kernel with an explicit backward (any floating dtype).

    The corner indices/weights of all samples are computed at once (a few dozen
    tensor ops in total); only the gathers, which would need ``rows x L x P x 4 x D``
    elements at once, run in chunks of about ``_TORCH_CHUNK_ELEMS`` elements.
    """

    @staticmethod
    def _terms(value, shapes, starts, loc):
        bs, nk, nh, hd = value.shape
        _, nq, _, nl, npt, _ = loc.shape
        locf = loc.contiguous().view(-1, nl, npt, 2)
        rows = torch.arange(locf.shape[0], dtype=torch.int64, device=value.device)
        return _corner_terms(locf, shapes.to(value.device), starts.to(value.device), rows,
                             nq, nk, nh)

    @staticmethod
    def forward(ctx, value, shapes, starts, loc, attn):
        bs, nk, nh, hd = value.shape
        _, nq, _, nl, npt, _ = loc.shape
        vflat = value.contiguous().view(-1, hd)
        idx, wgt, _, _, _ = _TorchMSDAFunction._terms(value, shapes, starts, loc)
        nrows = idx.shape[0]
        idx = idx.view(nrows, -1)
        coef = (wgt * attn.contiguous().view(nrows, nl, npt, 1)).view(nrows, 1, -1)
        out = value.new_empty((nrows, hd))
        step = _torch_rows_per_chunk(nl, npt, hd)
        for r0 in range(0, nrows, step):
            sl = slice(r0, r0 + step)
            gathered = vflat.index_select(0, idx[sl].reshape(-1)).view(-1, idx.shape[1], hd)
            torch.bmm(coef[sl], gathered, out=out[sl].view(-1, 1, hd))
        ctx.save_for_backward(value, shapes, starts, loc, attn)
        return out.view(bs, nq, nh * hd)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        value, shapes, starts, loc, attn = ctx.saved_tensors
        need_v, _, _, need_loc, need_attn = ctx.needs_input_grad
        bs, nk, nh, hd = value.shape
        _, nq, _, nl, npt, _ = loc.shape
        vflat = value.contiguous().view(-1, hd)
        idx, wgt, valid, (s, n, e, w), (hl, wl) = _TorchMSDAFunction._terms(
            value, shapes, starts, loc)
        nrows = idx.shape[0]
        ncorner = nl * npt * 4
        idx = idx.view(nrows, ncorner)
        a = attn.contiguous().view(nrows, nl, npt)
        g = grad_out.contiguous().to(value.dtype).view(nrows, hd)
        step = _torch_rows_per_chunk(nl, npt, hd)
        grad_value = torch.zeros_like(vflat) if need_v else None
        if need_v:
            coef = (wgt * a[..., None]).view(nrows, ncorner, 1)
            for r0 in range(0, nrows, step):
                sl = slice(r0, r0 + step)
                contrib = coef[sl] * g[sl].view(-1, 1, hd)
                grad_value.index_add_(0, idx[sl].reshape(-1), contrib.view(-1, hd))
        grad_loc = grad_attn = None
        if need_loc or need_attn:
            dots = value.new_empty((nrows, ncorner))
            for r0 in range(0, nrows, step):
                sl = slice(r0, r0 + step)
                gathered = vflat.index_select(0, idx[sl].reshape(-1)).view(-1, ncorner, hd)
                torch.bmm(gathered, g[sl].view(-1, hd, 1), out=dots[sl].view(-1, ncorner, 1))
            dots = dots.view(nrows, nl, npt, 4) * valid
            if need_attn:
                grad_attn = (dots * wgt).sum(-1).view_as(attn)
            if need_loc:
                d_nw, d_ne, d_sw, d_se = dots.unbind(-1)
                gx = ((d_ne - d_nw) * s + (d_se - d_sw) * n) * a * wl
                gy = ((d_sw - d_nw) * e + (d_se - d_ne) * w) * a * hl
                grad_loc = torch.stack([gx, gy], -1).view_as(loc)
        return (grad_value.view_as(value) if need_v else None, None, None, grad_loc,
                grad_attn)


# ---------------------------------------------------------------------------
# public functions
def _run(fn_cls, value, spatial_shapes, level_start_index, sampling_locations,
         attention_weights):
    shapes, starts = _check_inputs(value, spatial_shapes, level_start_index,
                                   sampling_locations, attention_weights)
    out_dtype = value.dtype
    cdt = _compute_dtype(value.dtype)
    bs, _, nh, hd = value.shape
    nq = sampling_locations.shape[1]
    if bs * nq == 0 or value.shape[1] == 0:
        return value.new_zeros((bs, nq, nh * hd))
    out = fn_cls.apply(value.to(cdt), shapes, starts, sampling_locations.to(cdt),
                       attention_weights.to(cdt))
    return out.to(out_dtype)


def ms_deform_attn_cpu(value: Tensor, spatial_shapes: Tensor, level_start_index: Tensor,
                       sampling_locations: Tensor, attention_weights: Tensor) -> Tensor:
    """Fast CPU multi-scale deformable attention (mmcv's functional layout).

    Equal to mmcv's ``multi_scale_deformable_attn_pytorch`` within float32 rounding
    (tested to 1e-5 in outputs and in the gradients of value, sampling locations and
    attention weights).  float32/float64 are computed natively, other dtypes
    (bf16/fp16 under autocast) in float32 with the result cast back.  Shapes: see
    the module docstring.  Raises ``ValueError`` naming the argument on bad shapes.
    """
    if value.device.type != 'cpu':
        raise ValueError(f'ms_deform_attn_cpu: value is on {value.device}; use '
                         'multi_scale_deformable_attn_fast for automatic dispatch')
    backend = get_msda_backend()
    if backend == 'mmcv':
        _check_inputs(value, spatial_shapes, level_start_index, sampling_locations,
                      attention_weights)
        return mmcv_msda_reference(value, spatial_shapes, level_start_index,
                                   sampling_locations, attention_weights)
    fn_cls = _ExtMSDAFunction if backend == 'ext' else _TorchMSDAFunction
    return _run(fn_cls, value, spatial_shapes, level_start_index, sampling_locations,
                attention_weights)


def ms_deform_attn_ext(value: Tensor, spatial_shapes: Tensor, level_start_index: Tensor,
                       sampling_locations: Tensor, attention_weights: Tensor) -> Tensor:
    """The compiled kernel whatever the backend setting (RuntimeError if unavailable)."""
    if _ext_loader.load_kernel() is None:
        raise RuntimeError('compiled MSDA kernel unavailable: '
                           f'{_ext_loader.kernel_error()}')
    if value.device.type != 'cpu':
        raise ValueError(f'ms_deform_attn_ext: value is on {value.device}, expected cpu')
    return _run(_ExtMSDAFunction, value, spatial_shapes, level_start_index,
                sampling_locations, attention_weights)


def ms_deform_attn_torch(value: Tensor, spatial_shapes: Tensor, level_start_index: Tensor,
                         sampling_locations: Tensor, attention_weights: Tensor) -> Tensor:
    """The pure-PyTorch kernel (any device/dtype), same contract as ms_deform_attn_cpu."""
    return _run(_TorchMSDAFunction, value, spatial_shapes, level_start_index,
                sampling_locations, attention_weights)


def _mmcv_cuda_op_available() -> bool:
    try:
        from mmcv.ops.multi_scale_deform_attn import ext_module  # noqa: F401
        from mmcv.utils import IS_CUDA_AVAILABLE
        return bool(IS_CUDA_AVAILABLE)
    except Exception:  # noqa: BLE001 - any import problem means "not available"
        return False


def multi_scale_deformable_attn_fast(value: Tensor, spatial_shapes: Tensor,
                                     level_start_index: Tensor, sampling_locations: Tensor,
                                     attention_weights: Tensor,
                                     im2col_step: int = 64) -> Tensor:
    """Dispatching multi-scale deformable attention.

    CUDA tensors: mmcv's compiled CUDA op (``MultiScaleDeformableAttnFunction``,
    ``im2col_step`` is passed on); CPU tensors: :func:`ms_deform_attn_cpu`; any
    other device: mmcv's PyTorch fallback.  Returns ``(bs, num_queries, embed_dims)``.
    """
    if value.is_cuda and _mmcv_cuda_op_available():
        from mmcv.ops.multi_scale_deform_attn import MultiScaleDeformableAttnFunction
        return MultiScaleDeformableAttnFunction.apply(value, spatial_shapes,
                                                      level_start_index,
                                                      sampling_locations,
                                                      attention_weights, im2col_step)
    if value.device.type == 'cpu':
        return ms_deform_attn_cpu(value, spatial_shapes, level_start_index,
                                  sampling_locations, attention_weights)
    return mmcv_msda_reference(value, spatial_shapes, level_start_index,
                               sampling_locations, attention_weights)

"""Fast CPU multi-scale deformable attention vs mmcv's PyTorch fallback."""
import os
import stat

import pytest
import torch
from mmcv.ops.multi_scale_deform_attn import multi_scale_deformable_attn_pytorch

from monogae.ops import _ext_loader, msda
from monogae.ops.msda import ms_deform_attn_cpu, multi_scale_deformable_attn_fast

BACKENDS = ['ext', 'torch']


def _backend_available(name):
    return name != 'ext' or _ext_loader.load_kernel() is not None


@pytest.fixture(params=BACKENDS)
def backend(request):
    if not _backend_available(request.param):
        pytest.fail(f'compiled kernel did not build: {_ext_loader.kernel_error()}')
    msda.set_msda_backend(request.param)
    yield request.param
    msda.set_msda_backend(None)


def make_inputs(shapes, bs=2, nq=40, nh=4, hd=8, npt=3, dtype=torch.float32, lo=-0.2,
                hi=1.2, seed=0):
    g = torch.Generator().manual_seed(seed)
    shapes = torch.tensor(shapes, dtype=torch.int64)
    sizes = shapes[:, 0] * shapes[:, 1]
    starts = torch.cat([sizes.new_zeros(1), sizes.cumsum(0)[:-1]])
    nl, nk = len(shapes), int(sizes.sum())
    value = torch.randn(bs, nk, nh, hd, generator=g, dtype=dtype)
    loc = torch.rand(bs, nq, nh, nl, npt, 2, generator=g, dtype=dtype) * (hi - lo) + lo
    attn = torch.rand(bs, nq, nh, nl, npt, generator=g, dtype=dtype)
    attn = (attn / attn.sum((-1, -2), keepdim=True))
    grad = torch.randn(bs, nq, nh * hd, generator=g, dtype=dtype)
    return value, shapes, starts, loc, attn, grad


def run_both(value, shapes, starts, loc, attn, grad):
    """(out, grad_value, grad_loc, grad_attn) of mmcv's fallback and of ours."""
    results = []
    for fn in (lambda v, lc, a: multi_scale_deformable_attn_pytorch(v, shapes, lc, a),
               lambda v, lc, a: ms_deform_attn_cpu(v, shapes, starts, lc, a)):
        v, lc, a = (t.clone().requires_grad_() for t in (value, loc, attn))
        out = fn(v, lc, a)
        out.backward(grad)
        results.append((out.detach(), v.grad, lc.grad, a.grad))
    return results


def assert_close_scaled(ours, ref, tol, names=('out', 'grad_value', 'grad_loc',
                                               'grad_attn')):
    """|ours - ref| <= tol * max(1, max|ref|) per tensor (float32 rounding of the
    reference itself grows with the tensor's scale)."""
    for name, a, b in zip(names, ours, ref):
        assert a.shape == b.shape, name
        assert torch.isfinite(a).all(), name
        scale = max(1.0, float(b.abs().max()))
        err = float((a - b).abs().max())
        assert err <= tol * scale, f'{name}: max abs diff {err:.3g} > {tol} * {scale:.3g}'


SHAPES = [[7, 11], [4, 6], [2, 3], [1, 2]]


@pytest.mark.parametrize('lo,hi', [(0.0, 1.0), (-0.3, 1.3), (-2.0, 3.0)])
def test_float32_matches_mmcv_fallback(backend, lo, hi):
    inputs = make_inputs(SHAPES, lo=lo, hi=hi)
    ref, ours = run_both(*inputs)
    assert_close_scaled(ours, ref, 1e-5)
    # the test can fail: gradients are not trivially zero
    assert float(ref[2].abs().max()) > 1.0 and float(ref[1].abs().max()) > 0.1


@pytest.mark.parametrize('fused', [True, False])
def test_both_coordinate_roundings_match(backend, fused, monkeypatch):
    """The kernels copy grid_sample's rounding of x = (g + 1) * W/2 - 0.5 (fused
    multiply-add on AVX2/AVX-512 builds of torch, two roundings on scalar builds);
    both variants stay within tolerance of this torch's fallback on random inputs."""
    monkeypatch.setattr(msda, '_FUSED_COORDS', fused)
    inputs = make_inputs(SHAPES, seed=11)
    ref, ours = run_both(*inputs)
    assert_close_scaled(ours, ref, 1e-5)


def test_probe_detects_this_torchs_rounding(backend):
    """With the probed variant, sampling on exact pixel grid points agrees with
    grid_sample to a few ulps (a wrong variant flips floor() on some samples)."""
    assert isinstance(msda.grid_sample_uses_fma(), bool)
    value, shapes, starts, _, _, _ = make_inputs([[64, 116]], bs=1, nq=1, nh=1, hd=4,
                                                 npt=1, seed=12)
    gen = torch.Generator().manual_seed(13)
    loc = torch.rand(1, 20000, 1, 1, 1, 2, generator=gen)
    attn = torch.ones(1, 20000, 1, 1, 1)
    out = ms_deform_attn_cpu(value, shapes, starts, loc, attn)
    ref = multi_scale_deformable_attn_pytorch(value, shapes, loc, attn)
    assert float((out - ref).abs().max()) < 2e-6


def test_float64_matches_mmcv_fallback_exactly(backend):
    inputs = make_inputs(SHAPES, dtype=torch.float64, seed=1)
    ref, ours = run_both(*inputs)
    assert_close_scaled(ours, ref, 1e-11)


def test_borders_and_pixel_grid_points(backend):
    """Samples exactly on pixel centres (integer x, y), on the map's edges, on
    x = -1 / x = W (corners with zero weight but non-zero location gradient) and
    just outside."""
    value, shapes, starts, _, _, _ = make_inputs(SHAPES, nq=1, seed=2)
    bs, _, nh, hd = value.shape
    cands = []
    for h_l, w_l in SHAPES:
        xs = [(i + 0.5) / w_l for i in range(-2, w_l + 2)]
        xs += [0.0, 1.0, -0.5 / w_l, (w_l + 0.5) / w_l]
        ys = [(j + 0.5) / h_l for j in range(-2, h_l + 2)] + [0.0, 1.0]
        cands.append(torch.tensor([(x, y) for x in xs for y in ys], dtype=torch.float64))
    n = min(len(c) for c in cands)
    npt = 3
    nq = n // npt
    loc = torch.stack([c[:nq * npt].view(nq, npt, 2) for c in cands], 1)  # (nq, L, P, 2)
    loc = loc[None, :, None].expand(bs, nq, nh, len(SHAPES), npt, 2).float().contiguous()
    attn = torch.rand(bs, nq, nh, len(SHAPES), npt, generator=torch.Generator().manual_seed(3))
    grad = torch.randn(bs, nq, nh * hd, generator=torch.Generator().manual_seed(4))
    ref, ours = run_both(value, shapes, starts, loc, attn, grad)
    assert_close_scaled(ours, ref, 1e-5)


def test_other_sizes_and_batch(backend):
    # 3 heads of 5 channels, 2 levels, 1 point, batch 3
    inputs = make_inputs([[5, 3], [2, 7]], bs=3, nq=17, nh=3, hd=5, npt=1, seed=5)
    ref, ours = run_both(*inputs)
    assert_close_scaled(ours, ref, 1e-5)


def test_gradcheck(backend):
    value, shapes, starts, loc, attn, _ = make_inputs(
        [[3, 4], [2, 2]], bs=1, nq=3, nh=2, hd=3, npt=2, dtype=torch.float64, seed=6)
    args = [value.requires_grad_(), shapes, starts, loc.requires_grad_(),
            attn.requires_grad_()]
    assert torch.autograd.gradcheck(ms_deform_attn_cpu, args, eps=1e-7, atol=1e-6)


def test_non_finite_locations_contribute_nothing(backend):
    value, shapes, starts, loc, attn, grad = make_inputs(SHAPES, bs=1, nq=5, seed=7)
    bad = loc.clone()
    bad[0, 1, 2, 0, 1] = float('nan')
    bad[0, 3, 0, 1, 0, 0] = float('inf')
    bad[0, 4, 1, 2, 2, 1] = -float('inf')
    keep = attn.clone()
    for q, h, lv, p in [(1, 2, 0, 1), (3, 0, 1, 0), (4, 1, 2, 2)]:
        keep[0, q, h, lv, p] = 0
    lc = bad.clone().requires_grad_()
    a = attn.clone().requires_grad_()
    out = ms_deform_attn_cpu(value, shapes, starts, lc, a)
    out.backward(grad)
    expect = multi_scale_deformable_attn_pytorch(value, shapes, loc, keep)
    assert torch.allclose(out, expect, atol=1e-6)
    assert torch.isfinite(lc.grad).all() and torch.isfinite(a.grad).all()
    assert float(lc.grad[0, 1, 2, 0, 1].abs().max()) == 0.0
    assert float(a.grad[0, 3, 0, 1, 0]) == 0.0


def test_only_some_inputs_require_grad(backend):
    value, shapes, starts, loc, attn, grad = make_inputs(SHAPES, bs=1, nq=6, seed=8)
    lc = loc.clone().requires_grad_()
    out = ms_deform_attn_cpu(value, shapes, starts, lc, attn)
    out.backward(grad)
    ref_loc = loc.clone().requires_grad_()
    multi_scale_deformable_attn_pytorch(value, shapes, ref_loc, attn).backward(grad)
    assert torch.allclose(lc.grad, ref_loc.grad, atol=1e-4)


def test_empty_queries(backend):
    value, shapes, starts, loc, attn, _ = make_inputs(SHAPES, bs=2, nq=0)
    out = ms_deform_attn_cpu(value, shapes, starts, loc, attn)
    assert out.shape == (2, 0, value.shape[2] * value.shape[3])


def test_bfloat16_computed_in_float32(backend):
    value, shapes, starts, loc, attn, _ = make_inputs(SHAPES, bs=1, nq=8, seed=9)
    out16 = ms_deform_attn_cpu(value.bfloat16(), shapes, starts, loc.bfloat16(),
                               attn.bfloat16())
    assert out16.dtype == torch.bfloat16
    ref = multi_scale_deformable_attn_pytorch(value.bfloat16().float(), shapes,
                                              loc.bfloat16().float(), attn.bfloat16().float())
    assert torch.allclose(out16.float(), ref, atol=2e-2, rtol=1e-2)


@pytest.mark.parametrize('field,mutate', [
    ('spatial_shapes',
     lambda a: a.update(shapes=torch.tensor([[7, 11], [4, 6], [2, 3], [1, 3]]))),
    ('level_start_index', lambda a: a.update(starts=a['starts'] + 1)),
    ('attention_weights', lambda a: a.update(attn=a['attn'][..., :1])),
    ('sampling_locations', lambda a: a.update(loc=a['loc'][..., :1])),
    ('value', lambda a: a.update(value=a['value'][0])),
])
def test_bad_inputs_name_the_field(field, mutate):
    value, shapes, starts, loc, attn, _ = make_inputs(SHAPES, bs=1, nq=2)
    args = dict(value=value, shapes=shapes, starts=starts, loc=loc, attn=attn)
    mutate(args)
    with pytest.raises(ValueError, match=field):
        ms_deform_attn_cpu(args['value'], args['shapes'], args['starts'], args['loc'],
                           args['attn'])


def test_dispatch_picks_fast_kernel_on_cpu(monkeypatch):
    assert msda.get_msda_backend() in ('ext', 'mmcv')
    if _ext_loader.load_kernel() is not None:
        assert msda.get_msda_backend() == 'ext'
    calls = []
    orig = msda.ms_deform_attn_cpu
    monkeypatch.setattr(msda, 'ms_deform_attn_cpu',
                        lambda *a: calls.append(1) or orig(*a))
    import mmcv.ops.multi_scale_deform_attn as mm
    monkeypatch.setattr(mm, 'multi_scale_deformable_attn_pytorch',
                        lambda *a: pytest.fail('mmcv fallback called'))
    value, shapes, starts, loc, attn, _ = make_inputs(SHAPES, bs=1, nq=3)
    out = multi_scale_deformable_attn_fast(value, shapes, starts, loc, attn)
    assert calls == [1] and out.shape == (1, 3, value.shape[2] * value.shape[3])


def test_falls_back_to_mmcv_without_kernel(monkeypatch):
    monkeypatch.setattr(_ext_loader, 'load_kernel', lambda: None)
    assert msda.get_msda_backend() == 'mmcv'
    msda.set_msda_backend('ext')
    try:
        with pytest.raises(RuntimeError, match='compiled kernel'):
            msda.get_msda_backend()
    finally:
        msda.set_msda_backend(None)
    inputs = make_inputs(SHAPES, bs=1, nq=4)
    ref, ours = run_both(*inputs)
    assert_close_scaled(ours, ref, 1e-5)


def test_build_failure_is_reported_not_raised(tmp_path, monkeypatch):
    fake = tmp_path / 'broken-c++'
    fake.write_text('#!/bin/sh\necho "fatal: broken compiler" >&2\nexit 3\n')
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv('CXX', str(fake))
    monkeypatch.setenv('MONOGAE_EXT_DIR', str(tmp_path / 'cache'))
    monkeypatch.setattr(_ext_loader, '_error', None)
    monkeypatch.setattr(_ext_loader, '_lib_path', None)
    assert _ext_loader._build_and_load() is None
    assert 'broken compiler' in _ext_loader._error
    assert not list((tmp_path / 'cache').glob('*.so'))  # no half-written library


def test_build_cache_reused(tmp_path, monkeypatch):
    if _ext_loader._compiler() is None:
        pytest.skip('no C++ compiler on this machine')
    monkeypatch.setenv('MONOGAE_EXT_DIR', str(tmp_path))
    monkeypatch.setattr(_ext_loader, '_lib_path', None)
    assert _ext_loader._build_and_load() is not None
    built = list(tmp_path.glob('msda_cpu_*.so'))
    assert len(built) == 1
    mtime = os.stat(built[0]).st_mtime_ns
    assert _ext_loader._build_and_load() is not None
    assert os.stat(built[0]).st_mtime_ns == mtime


@pytest.mark.parametrize('total,parts', [(10, 3), (2, 8), (7, 1), (0, 2)])
def test_split_range_covers_exactly(total, parts):
    ranges = _ext_loader.split_range(total, parts)
    covered = [i for b, e in ranges for i in range(b, e)]
    assert covered == list(range(total))
    assert len(ranges) <= max(1, parts)


def test_parallel_for_runs_every_index_once():
    seen = torch.zeros(1000, dtype=torch.int64)

    def fn(b, e):
        seen[b:e] += 1

    _ext_loader.parallel_for(fn, 1000, num_threads=4)
    assert bool((seen == 1).all())


@pytest.mark.skipif(not hasattr(os, 'fork'), reason='needs fork')
def test_kernel_works_in_forked_child():
    """A forked child (e.g. a data-loader worker) gets a fresh thread pool."""
    import multiprocessing as mp
    inputs = make_inputs(SHAPES, bs=1, nq=30, seed=21)
    value, shapes, starts, loc, attn, _ = inputs
    ms_deform_attn_cpu(value, shapes, starts, loc, attn)  # parent pool exists now
    expect = multi_scale_deformable_attn_pytorch(value, shapes, loc, attn)
    ctx = mp.get_context('fork')
    q = ctx.Queue()

    def child():
        torch.set_num_threads(2)
        out = ms_deform_attn_cpu(value, shapes, starts, loc, attn)
        q.put(float((out - expect).abs().max()))

    p = ctx.Process(target=child)
    p.start()
    p.join(60)
    assert p.exitcode == 0
    assert q.get(timeout=5) < 1e-5


def test_openmp_build_runs_on_torchs_runtime_and_matches_the_pool(monkeypatch):
    """The OpenMP entry points share torch's libgomp (no second runtime loaded) and give
    the same forward and gradients, bit for bit, as the thread-pool path."""
    lib = _ext_loader.load_kernel()
    if lib is None or not _ext_loader.kernel_uses_openmp(lib):
        pytest.skip('kernel not built with OpenMP here')
    gomp = [p for p in _ext_loader.loaded_openmp_runtimes()
            if os.path.basename(p).startswith('libgomp.so')]
    torch_lib = os.path.realpath(os.path.join(os.path.dirname(torch.__file__), 'lib'))
    assert all(os.path.realpath(os.path.dirname(p)) == torch_lib for p in gomp), gomp

    def run():
        value, shapes, starts, loc, attn, _ = make_inputs(SHAPES, bs=2, nq=50, seed=23)
        for t in (value, loc, attn):
            t.requires_grad_(True)
        out = ms_deform_attn_cpu(value, shapes, starts, loc, attn)
        out.backward(torch.arange(out.numel(), dtype=out.dtype).reshape(out.shape) % 7)
        return out.detach(), value.grad, loc.grad, attn.grad

    old = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        monkeypatch.setenv('MONOGAE_MSDA_OPENMP', '1')
        a = run()
        monkeypatch.setenv('MONOGAE_MSDA_OPENMP', '0')
        b = run()
    finally:
        torch.set_num_threads(old)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_run_kernel_takes_the_pool_by_default_and_openmp_only_when_asked(monkeypatch):
    """Default: the range entry point on the thread pool (measured faster with the tools'
    passive OpenMP waiting); ``MONOGAE_MSDA_OPENMP=1`` selects the OpenMP entry point."""
    calls = []

    class FakeLib:
        def monogae_msda_openmp(self):
            return 1

        def monogae_msda_forward_f32(self, *args):
            calls.append(('pool', args[-2:]))

        def monogae_msda_forward_omp_f32(self, *args):
            calls.append(('omp', args[-1]))

    monkeypatch.setattr(_ext_loader, '_load_pid', os.getpid())
    monkeypatch.delenv('MONOGAE_MSDA_OPENMP', raising=False)
    _ext_loader.run_kernel(FakeLib(), 'forward', 'f32', ('a',), 10)
    assert calls and all(kind == 'pool' for kind, _ in calls)
    assert sorted(r for _, r in calls)[0][0] == 0 and max(e for _, (b, e) in calls) == 10
    calls.clear()
    monkeypatch.setenv('MONOGAE_MSDA_OPENMP', '1')
    _ext_loader.run_kernel(FakeLib(), 'forward', 'f32', ('a',), 10)
    assert calls == [('omp', 10)]

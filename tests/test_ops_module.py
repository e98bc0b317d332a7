"""FastMultiScaleDeformableAttention: drop-in for mmcv's module, and the mmcv patch."""
import pytest
import torch
from mmcv.ops.multi_scale_deform_attn import MultiScaleDeformableAttention

import monogae  # noqa: F401  (registers, patches)
from monogae.ops import (FastMultiScaleDeformableAttention, is_mmcv_msda_patched,
                         patch_mmcv_msda, unpatch_mmcv_msda)
from monogae.ops import modules as ops_modules
from mmdet3d.registry import MODELS

SHAPES = torch.tensor([[6, 10], [3, 5], [2, 3]])
CFG = dict(embed_dims=32, num_heads=4, num_levels=3, num_points=2, dropout=0.0)


def _inputs(bs=2, nq=12, ref_dim=2, batch_first=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    nv = int((SHAPES[:, 0] * SHAPES[:, 1]).sum())
    sizes = SHAPES[:, 0] * SHAPES[:, 1]
    start = torch.cat([sizes.new_zeros(1), sizes.cumsum(0)[:-1]])
    q = torch.randn(nq, bs, 32, generator=g)
    v = torch.randn(nv, bs, 32, generator=g)
    pos = torch.randn(nq, bs, 32, generator=g)
    ref = torch.rand(bs, nq, 3, ref_dim, generator=g)
    mask = torch.rand(bs, nv, generator=g) < 0.2
    if batch_first:
        q, v, pos = q.transpose(0, 1), v.transpose(0, 1), pos.transpose(0, 1)
    return dict(query=q, value=v, query_pos=pos, reference_points=ref,
                spatial_shapes=SHAPES, level_start_index=start, key_padding_mask=mask)


def _randomise(module, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3)


def _mmcv_reference(module, **kw):
    return ops_modules.mmcv_original_forward()(module, **kw)


@pytest.mark.parametrize('ref_dim', [2, 4])
@pytest.mark.parametrize('batch_first', [False, True])
def test_fast_module_equals_mmcv_module(ref_dim, batch_first):
    torch.manual_seed(0)
    mm = MultiScaleDeformableAttention(**CFG, batch_first=batch_first)
    _randomise(mm)
    fast = FastMultiScaleDeformableAttention(**CFG, batch_first=batch_first)
    fast.load_state_dict(mm.state_dict())  # mmcv -> ours
    kw = _inputs(ref_dim=ref_dim, batch_first=batch_first)
    q_ref = kw['query'].clone().requires_grad_()
    q_fast = kw['query'].clone().requires_grad_()
    out_ref = _mmcv_reference(mm, **{**kw, 'query': q_ref})
    out_fast = fast(**{**kw, 'query': q_fast})
    assert out_fast.shape == kw['query'].shape
    assert torch.allclose(out_fast, out_ref, atol=1e-5)
    g = torch.randn_like(out_ref)
    out_ref.backward(g)
    out_fast.backward(g)
    assert torch.allclose(q_fast.grad, q_ref.grad, atol=1e-4, rtol=1e-5)
    for (name, p_ref), (_, p_fast) in zip(mm.named_parameters(), fast.named_parameters()):
        scale = max(1.0, float(p_ref.grad.abs().max()))
        assert float((p_fast.grad - p_ref.grad).abs().max()) <= 1e-5 * scale, name


@pytest.mark.parametrize('ref_dim', [2, 4])
@pytest.mark.parametrize('batch_first', [False, True])
def test_projection_after_sampling_equals_mmcv_module(ref_dim, batch_first):
    """``project_after_sampling=True``: mmcv's result and gradients (bias through the
    border corners, padded keys), the same parameters."""
    torch.manual_seed(0)
    mm = MultiScaleDeformableAttention(**CFG, batch_first=batch_first)
    _randomise(mm)
    fast = FastMultiScaleDeformableAttention(**CFG, batch_first=batch_first,
                                             project_after_sampling=True)
    fast.load_state_dict(mm.state_dict())
    kw = _inputs(ref_dim=ref_dim, batch_first=batch_first)
    # references beyond the map: corners fall outside, the bias must shrink with them
    kw['reference_points'] = kw['reference_points'] * 1.6 - 0.3
    ins_ref = {k: kw[k].clone().requires_grad_() for k in ('query', 'value')}
    ins_fast = {k: kw[k].clone().requires_grad_() for k in ('query', 'value')}
    out_ref = _mmcv_reference(mm, **{**kw, **ins_ref})
    out_fast = fast(**{**kw, **ins_fast})
    assert torch.allclose(out_fast, out_ref, atol=1e-5)
    g = torch.randn_like(out_ref)
    out_ref.backward(g)
    out_fast.backward(g)
    for k in ins_ref:
        assert torch.allclose(ins_fast[k].grad, ins_ref[k].grad, atol=1e-4, rtol=1e-5), k
    for (name, p_ref), (_, p_fast) in zip(mm.named_parameters(), fast.named_parameters()):
        scale = max(1.0, float(p_ref.grad.abs().max()))
        assert float((p_fast.grad - p_ref.grad).abs().max()) <= 1e-5 * scale, name
    with pytest.raises(ValueError, match='value_proj_ratio=1'):
        FastMultiScaleDeformableAttention(**CFG, value_proj_ratio=0.5,
                                          project_after_sampling=True)


def test_state_dict_interchange_both_ways():
    fast = FastMultiScaleDeformableAttention(**CFG)
    _randomise(fast, seed=3)
    mm = MultiScaleDeformableAttention(**CFG)
    missing, unexpected = mm.load_state_dict(fast.state_dict(), strict=True)
    assert not missing and not unexpected
    assert fast.state_dict().keys() == mm.state_dict().keys()
    for k, v in fast.state_dict().items():
        assert torch.equal(v, mm.state_dict()[k]), k


def test_default_init_matches_mmcv():
    torch.manual_seed(5)
    a = FastMultiScaleDeformableAttention(**CFG)
    torch.manual_seed(5)
    b = MultiScaleDeformableAttention(**CFG)
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), k


def test_registered_and_buildable():
    m = MODELS.build(dict(type='FastMultiScaleDeformableAttention', **CFG))
    assert isinstance(m, FastMultiScaleDeformableAttention)
    assert isinstance(m, MultiScaleDeformableAttention)


def test_deprecated_residual_keyword():
    m = FastMultiScaleDeformableAttention(**CFG)
    kw = _inputs()
    ident = torch.randn_like(kw['query'])
    with pytest.warns(DeprecationWarning):
        a = m(**kw, residual=ident)
    b = m(**kw, identity=ident)
    assert torch.allclose(a, b)


def test_spatial_shape_mismatch_raises():
    m = FastMultiScaleDeformableAttention(**CFG)
    kw = _inputs()
    kw['value'] = kw['value'][:-1]
    kw['key_padding_mask'] = None
    with pytest.raises(ValueError, match='spatial_shapes'):
        m(**kw)


def test_patch_is_idempotent_and_reversible(monkeypatch):
    assert is_mmcv_msda_patched()  # done by `import monogae`
    assert patch_mmcv_msda() is False  # second call changes nothing
    try:
        assert unpatch_mmcv_msda() is True
        assert not is_mmcv_msda_patched()
        assert unpatch_mmcv_msda() is False
        assert MultiScaleDeformableAttention.forward is ops_modules.mmcv_original_forward()
    finally:
        assert patch_mmcv_msda() is True
    assert is_mmcv_msda_patched()


def test_patched_mmcv_module_uses_fast_kernel_on_cpu(monkeypatch):
    import mmcv.ops.multi_scale_deform_attn as mm_mod
    calls = []
    orig = ops_modules.multi_scale_deformable_attn_fast
    monkeypatch.setattr(ops_modules, 'multi_scale_deformable_attn_fast',
                        lambda *a: calls.append(a[0].device.type) or orig(*a))
    monkeypatch.setattr(mm_mod, 'multi_scale_deformable_attn_pytorch',
                        lambda *a: pytest.fail('mmcv fallback used on CPU'))
    m = MultiScaleDeformableAttention(**CFG)
    out = m(**_inputs())
    assert calls == ['cpu'] and out.shape == (12, 2, 32)


def test_mmdet_encoder_layer_gets_fast_forward():
    """mmdet builds mmcv's class directly; after the patch its forward is ours."""
    from mmdet.models.layers.transformer import DeformableDetrTransformerEncoderLayer
    layer = DeformableDetrTransformerEncoderLayer(
        self_attn_cfg=dict(embed_dims=32, num_heads=4, num_levels=3, num_points=2,
                           batch_first=True),
        ffn_cfg=dict(embed_dims=32, feedforward_channels=64))
    assert type(layer.self_attn).forward is ops_modules._fast_forward


def test_small_model_same_outputs_with_mmcv_fallback():
    """The whole small MonoGAE (random init) gives the same raw outputs whether its
    deformable attentions run on the fast kernel or on mmcv's fallback."""
    from pathlib import Path

    from mmengine.config import Config

    from monogae.ops import msda
    cfg_path = Path(__file__).resolve().parents[1] / 'configs/_base_/models/monogae_r18_small.py'
    if not cfg_path.is_file():
        pytest.skip(f'{cfg_path} not found')
    cfg = Config.fromfile(str(cfg_path))
    torch.manual_seed(0)
    model = MODELS.build(cfg.model)  # constructor init suffices (init_weights only logs)
    model.eval()
    imgs = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        fast = model._forward({'imgs': imgs})
        msda.set_msda_backend('mmcv')
        try:
            ref = model._forward({'imgs': imgs})
        finally:
            msda.set_msda_backend(None)
    compared = 0
    for k, v in ref.items():
        if torch.is_tensor(v):
            scale = max(1.0, float(v.abs().max()))
            assert float((fast[k] - v).abs().max()) <= 1e-5 * scale, k
            compared += 1
    assert compared >= 3
    # the decoder's cross-attention projects after its sampling in the small config
    layer = model.decoder.layers[0].cross_attn
    assert isinstance(layer, FastMultiScaleDeformableAttention) and \
        layer.project_after_sampling

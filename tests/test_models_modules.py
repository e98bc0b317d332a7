"""MonoGAE components on their own: registry, visual encoder, ground cross-attention,
decoder, ground feature module (shapes, masks, switches, errors)."""
import pytest
import torch
from mmcv.ops import MultiScaleDeformableAttention
from mmdet3d.registry import MODELS

import monogae.models  # noqa: F401
from monogae.models.layers import build_deformable_attention
from monogae.models.testing import make_fake_batch

C = 32


def _msda(**kw):
    cfg = dict(embed_dims=C, num_heads=4, num_levels=2, num_points=2, dropout=0.0)
    cfg.update(kw)
    return cfg


def _levels(b=2, shapes=((8, 12), (4, 6))):
    spatial = torch.tensor(shapes, dtype=torch.long)
    start = torch.cat([spatial.new_zeros(1), spatial.prod(1).cumsum(0)[:-1]])
    n = int(spatial.prod(1).sum())
    return spatial, start, n


def test_registry_default_msda_and_switch_by_name():
    # mmcv's class is reachable through mmdet3d's registry (parent = mmengine root)
    assert MODELS.get('MultiScaleDeformableAttention') is MultiScaleDeformableAttention
    attn = build_deformable_attention(_msda())
    assert type(attn) is MultiScaleDeformableAttention and attn.batch_first

    @MODELS.register_module(name='_TestMSDA', force=True)
    class _TestMSDA(MultiScaleDeformableAttention):
        pass

    assert type(build_deformable_attention(_msda(type='_TestMSDA'))) is _TestMSDA
    with pytest.raises(ValueError, match='batch-first'):
        build_deformable_attention(_msda(batch_first=False))
    # whatever the plugin's fast attention is, configs can name it
    if MODELS.get('FastMultiScaleDeformableAttention') is not None:
        fast = build_deformable_attention(_msda(type='FastMultiScaleDeformableAttention'))
        assert fast.embed_dims == C


def test_visual_encoder_shapes_and_padding_mask():
    spatial, start, n = _levels()
    enc = MODELS.build(dict(type='VisualEncoder', num_layers=2, layer_cfg=dict(
        self_attn_cfg=_msda(), ffn_cfg=dict(embed_dims=C, feedforward_channels=64))))
    enc.eval()
    assert len(enc.layers) == 2 and enc.embed_dims == C
    q = torch.randn(2, n, C)
    pos = torch.randn(2, n, C)
    # image 1: right half of every level padded
    mask = torch.zeros(2, n, dtype=torch.bool)
    m0 = torch.zeros(8, 12, dtype=torch.bool)
    m0[:, 6:] = True
    m1 = torch.zeros(4, 6, dtype=torch.bool)
    m1[:, 3:] = True
    mask[1] = torch.cat([m0.flatten(), m1.flatten()])
    vr = torch.ones(2, 2, 2)
    vr[1, :, 0] = 0.5
    out = enc(q, pos, mask, spatial, start, vr)
    assert out.shape == (2, n, C) and torch.isfinite(out).all()
    # changing padded features does not change the valid tokens of that image
    q2 = q.clone()
    q2[1, mask[1]] = 100.0
    out2 = enc(q2, pos, mask, spatial, start, vr)
    assert torch.allclose(out[1, ~mask[1]], out2[1, ~mask[1]], atol=1e-5)
    assert torch.allclose(out[0], out2[0])
    # without the mask the padded values leak into valid tokens
    out3 = enc(q2, pos, None, spatial, start, vr)
    assert not torch.allclose(out[1, ~mask[1]], out3[1, ~mask[1]], atol=1e-3)


def test_ground_cross_attention_weights_and_mask():
    attn = MODELS.build(dict(type='GroundCrossAttention', embed_dims=C, num_heads=4))
    q = torch.randn(2, 5, C)
    k = torch.randn(2, 7, C)
    kmask = torch.zeros(2, 7, dtype=torch.bool)
    kmask[1, 4:] = True
    attn.train()
    attn(q, k, k, key_padding_mask=kmask)
    assert attn.last_attn_weights is None  # not kept while training by default
    attn.eval()
    out = attn(q, k, k, key_padding_mask=kmask)
    w = attn.last_attn_weights
    assert out.shape == q.shape and w.shape == (2, 4, 5, 7)
    assert torch.allclose(w.sum(-1), torch.ones(2, 4, 5), atol=1e-5)
    assert float(w[1, :, :, 4:].abs().max()) == 0.0
    attn.keep_attn_weights = False
    attn(q, k, k)
    assert attn.last_attn_weights is None


def _decoder(num_layers=3, with_ground_attn=True):
    return MODELS.build(dict(type='GroundGuidedDecoder', num_layers=num_layers, layer_cfg=dict(
        with_ground_attn=with_ground_attn,
        ground_attn_cfg=dict(embed_dims=C, num_heads=4),
        self_attn_cfg=dict(embed_dims=C, num_heads=4),
        cross_attn_cfg=_msda(),
        ffn_cfg=dict(embed_dims=C, feedforward_channels=64))))


def test_decoder_shapes_refinement_and_attention_weights():
    from mmdet.models.layers.transformer import MLP
    spatial, start, n = _levels()
    dec = _decoder(3)
    dec.eval()
    b, nq, k = 2, 6, 20
    query, qpos = torch.randn(b, nq, C), torch.randn(b, nq, C)
    ref = torch.rand(b, nq, 2) * 0.8 + 0.1
    kw = dict(query=query, query_pos=qpos, value=torch.randn(b, n, C), key_padding_mask=None,
              reference_points=ref, spatial_shapes=spatial, level_start_index=start,
              valid_ratios=torch.ones(b, 2, 2), ground_embed=torch.randn(b, k, C),
              ground_pos=torch.randn(b, k, C), ground_mask=None)
    hs, refs = dec(**kw)
    assert hs.shape == (3, b, nq, C) and refs.shape == (4, b, nq, 2)
    assert torch.equal(refs[0], ref) and torch.equal(refs[3], ref)  # no refinement
    regs = torch.nn.ModuleList([MLP(C, C, 6, 2) for _ in range(3)])
    hs2, refs2 = dec(**kw, reg_branches=regs)
    assert not torch.allclose(refs2[1], ref)
    assert ((refs2 > 0) & (refs2 < 1)).all() and not refs2.requires_grad
    w = dec.ground_attn_weights()
    assert len(w) == 3 and w[0].shape == (b, 4, nq, k)
    with pytest.raises(ValueError, match='ground_embed'):
        dec(**dict(kw, ground_embed=None))
    no_ground = _decoder(2, with_ground_attn=False)
    hs3, _ = no_ground(**dict(kw, ground_embed=None))
    assert hs3.shape == (2, b, nq, C) and no_ground.ground_attn_weights() is None
    assert not any('ground_attn' in name for name, _ in no_ground.named_parameters())
    with pytest.raises(ValueError):
        dec(**dict(kw, reference_points=torch.rand(b, nq, 4)))


def _ground_module(**kw):
    cfg = dict(type='GroundFeatureModule', in_channels=C, embed_dims=C, num_convs=1,
               encoder=dict(num_layers=1, layer_cfg=dict(
                   self_attn_cfg=dict(embed_dims=C, num_heads=4),
                   ffn_cfg=dict(embed_dims=C, feedforward_channels=64))),
               positional_encoding=dict(num_feats=C // 2, normalize=True),
               norm_cfg=dict(type='GN', num_groups=8))
    cfg.update(kw)
    return MODELS.build(cfg)


def _feats(b=2, h=128, w=224):
    return [torch.randn(b, C, h // s, w // s) for s in (8, 16, 32, 64)]


@pytest.mark.parametrize('repr_,channels', [('refined', 4), ('equation', 4), ('depth', 1)])
def test_ground_module_shapes_and_loss(repr_, channels):
    gm = _ground_module(ground_repr=repr_)
    out = gm(_feats())
    assert out['ground_feat'].shape == (2, C, 8, 14)
    assert out['ground_embed'].shape == (2, 8 * 14, C)
    assert out['ground_pos'].shape == (2, 8 * 14, C)
    assert out['ground_map'].shape == (2, channels, 8, 14)
    assert out['ground_mask'] is None
    samples = make_fake_batch(2, (128, 224), ground_repr=repr_)['data_samples']
    loss = gm.loss(out['ground_map'], samples)['loss_ground']
    assert loss.dim() == 0 and float(loss.detach()) > 0
    loss.backward()
    assert gm.pred_out.weight.grad.abs().sum() > 0


def test_ground_module_fusion_and_switches():
    feats = _feats()
    bare = _ground_module(with_conv=False, with_ground_encoder=False,
                          with_ground_predictor=False)
    out = bare(feats)
    nearest = torch.nn.functional.interpolate
    fused = feats[1] + nearest(feats[0], size=(8, 14)) + nearest(feats[2], size=(8, 14))
    assert torch.allclose(out['ground_embed'], fused.flatten(2).transpose(1, 2))
    assert out['ground_map'] is None and bare.loss(None, []) == {}
    assert sum(p.numel() for p in bare.parameters()) == 0
    no_enc = _ground_module(with_ground_encoder=False)
    assert not hasattr(no_enc, 'encoder')
    out = no_enc(feats)
    assert torch.allclose(out['ground_embed'], out['ground_feat'].flatten(2).transpose(1, 2))
    full = _ground_module()
    assert hasattr(full, 'encoder') and hasattr(full, 'convs') and hasattr(full, 'predictor')
    # a zero-initialised predictor starts at the plane (0, -1, 0, 5)
    torch.nn.init.zeros_(full.pred_out.weight)
    gmap = full(feats)['ground_map']
    assert torch.allclose(gmap[:, :, 0, 0], torch.tensor([0.0, -1.0, 0.0, 5.0]).expand(2, 4))


def test_ground_module_padding_mask_and_errors():
    gm = _ground_module()
    gm.eval()
    feats = _feats()
    mask = torch.zeros(2, 8, 14, dtype=torch.bool)
    mask[1, :, 10:] = True
    out = gm(feats, mask)
    assert out['ground_mask'].shape == (2, 8 * 14) and out['ground_mask'][1].sum() == 32
    with pytest.raises(ValueError, match='mask shape'):
        gm(feats, mask[:, :4])
    with pytest.raises(ValueError, match='ground_repr'):
        _ground_module(ground_repr='plane')
    samples = make_fake_batch(2, (128, 224))['data_samples']
    del samples[1].gt_ground_map
    with pytest.raises(KeyError, match='gt_ground_map'):
        gm.loss(out['ground_map'], samples)
    samples = make_fake_batch(2, (128, 224), ground_repr='depth')['data_samples']
    with pytest.raises(ValueError, match='gt_ground_map has shape'):
        gm.loss(out['ground_map'], samples)


def test_efficient_attention_matches_mmcv_multihead_attention():
    from mmcv.cnn.bricks.transformer import MultiheadAttention
    ref = MultiheadAttention(C, 4, batch_first=True).eval()
    ours = MODELS.build(dict(type='EfficientMultiheadAttention', embed_dims=C,
                             num_heads=4)).eval()
    ours.load_state_dict(ref.state_dict())  # same parameter names
    q, k = torch.randn(2, 5, C), torch.randn(2, 9, C)
    qp, kp = torch.randn(2, 5, C), torch.randn(2, 9, C)
    mask = torch.zeros(2, 9, dtype=torch.bool)
    mask[0, 6:] = True
    a = ref(query=q, key=k, value=k, query_pos=qp, key_pos=kp, key_padding_mask=mask)
    b = ours(q, k, k, query_pos=qp, key_pos=kp, key_padding_mask=mask)
    assert torch.allclose(a, b, atol=1e-5)
    assert ours.last_attn_weights is None  # self/visual attentions keep no weights


@pytest.mark.parametrize('need_weights', [False, True])
def test_efficient_attention_equals_its_torch_module_values_weights_and_grads(need_weights):
    """The batch-first path computes exactly what ``self.attn`` (nn.MultiheadAttention)
    computes: outputs, per-head weights and parameter gradients."""
    torch.manual_seed(0)
    ours = MODELS.build(dict(type='EfficientMultiheadAttention', embed_dims=C, num_heads=4,
                             keep_attn_weights=need_weights))
    q, k = torch.randn(2, 5, C), torch.randn(2, 9, C)
    mask = torch.zeros(2, 9, dtype=torch.bool)
    mask[1, 3:] = True
    out = ours(q, k, k, key_padding_mask=mask)
    out.square().sum().backward()
    grads = [p.grad.clone() for p in ours.parameters()]
    ours.zero_grad()
    ref, ref_w = ours.attn(q, k, k, key_padding_mask=mask, need_weights=need_weights,
                           average_attn_weights=False)
    (q + ref).square().sum().backward()
    assert torch.allclose(out, q + ref, atol=1e-5)
    for g, p in zip(grads, ours.parameters()):
        assert torch.allclose(g, p.grad, atol=1e-4, rtol=1e-4)
    if need_weights:
        assert torch.allclose(ours.last_attn_weights, ref_w, atol=1e-6)
        assert float(ours.last_attn_weights[1, ..., 3:].abs().max()) == 0.0
    else:
        assert ours.last_attn_weights is None


def test_efficient_attention_under_cpu_bf16_autocast_follows_fp32():
    torch.manual_seed(0)
    attn = MODELS.build(dict(type='EfficientMultiheadAttention', embed_dims=C,
                             num_heads=4)).eval()
    q = torch.randn(1, 40, C)
    with torch.inference_mode():
        ref = attn(q, query_pos=torch.zeros_like(q))
        with torch.autocast('cpu', dtype=torch.bfloat16):
            low = attn(q, query_pos=torch.zeros_like(q))
    assert low.shape == ref.shape and not torch.equal(low, ref)  # bf16 did run
    assert torch.allclose(low.float(), ref, atol=5e-2, rtol=5e-2)


def test_ground_targets_of_smaller_images_are_padded_and_masked():
    gm = _ground_module()
    samples = make_fake_batch(1, (128, 224))['data_samples'] + \
        make_fake_batch(1, (96, 160))['data_samples']
    assert samples[1].gt_ground_map.shape == (4, 6, 10)
    tgt, mask = gm.get_targets(samples, (8, 14), 'cpu')
    assert tgt.shape == (2, 4, 8, 14) and mask.shape == (2, 8, 14)
    assert not mask[1, 6:].any() and not mask[1, :, 10:].any()
    assert torch.equal(mask[1, :6, :10], samples[1].gt_ground_mask)
    with pytest.raises(ValueError, match='gt_ground_map has shape'):
        gm.get_targets(samples, (6, 10), 'cpu')


def test_cached_sine_positional_encoding_is_mmdets_and_computed_once(monkeypatch):
    """CachedSinePositionalEncoding: mmdet's SinePositionalEncoding bitwise, for
    unpadded inputs of several shapes and with a mask; an unpadded shape is computed
    once (the same tensor comes back), masks every time; inference-mode results are
    kept apart; a deep copy starts with an empty cache."""
    import copy

    from mmdet.models.layers import SinePositionalEncoding

    from monogae.models.layers import CachedSinePositionalEncoding
    for kw in (dict(num_feats=16), dict(num_feats=16, normalize=True, offset=-0.5)):
        ref, enc = SinePositionalEncoding(**kw), CachedSinePositionalEncoding(**kw)
        calls = []
        real = SinePositionalEncoding.forward
        monkeypatch.setattr(SinePositionalEncoding, 'forward',
                            lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
        for shape in ((2, 32, 6, 10), (1, 32, 3, 5), (2, 32, 6, 10)):
            feat = torch.randn(shape)
            assert torch.equal(enc(None, input=feat), real(ref, None, input=feat))
        assert len(calls) == 2  # two distinct shapes, each computed once
        feat = torch.randn(2, 32, 6, 10)
        assert enc(None, input=feat) is enc(None, input=feat)
        mask = torch.zeros(2, 6, 10, dtype=torch.bool)
        mask[1, :, 7:] = True
        n = len(calls)
        assert torch.equal(enc(mask), real(ref, mask))
        enc(mask)
        assert len(calls) == n + 2  # masked: computed every time
        with torch.inference_mode():
            inf = enc(None, input=feat)
        assert inf.is_inference() and not enc(None, input=feat).is_inference()
        dup = copy.deepcopy(enc)
        assert dup._cache == {} and len(enc._cache) == 3
        monkeypatch.undo()

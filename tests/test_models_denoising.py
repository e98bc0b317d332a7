"""Query denoising (``MonoGAE(denoising=...)``, monogae.models.denoising): noise, the
self-attention mask, the isolation of the matching queries, the losses."""
import copy
import os.path as osp

import pytest
import torch
from mmengine import Config

import monogae.models  # noqa: F401
from monogae.models.denoising import (check_denoising_cfg, denoising_attn_mask,
                                      noised_references)
from monogae.models.layers import EfficientMultiheadAttention
from monogae.models.testing import (assert_same_test_outputs, build_seeded,
                                    extra_query_losses, make_fake_batch, train_losses)

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
SMALL = osp.join(ROOT, 'configs', '_base_', 'models', 'monogae_r18_small.py')
HW = (64, 128)

pytestmark = pytest.mark.usefixtures('one_thread')


def _model(denoising=None, refine=True, seed=0):
    """The small model with keypoints and proposal refinement (+ denoising)."""
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.update(num_queries=20, ground_prior='denorm', denoising=denoising,
               proposal_head=dict(type='DenseProposalHead', reg_radius=1))
    cfg.bbox_head.update(depth_from_ground='pred', refine_proposals=refine,
                         with_keypoints=True)
    return build_seeded(cfg, seed)


_losses = train_losses


def test_noised_references_stay_within_the_noise_bounds():
    g = torch.Generator().manual_seed(0)
    center = torch.tensor([[0.5, 0.5], [0.2, 0.7]]).repeat(500, 1)
    lrtb = torch.tensor([[0.1, 0.05, 0.02, 0.08], [0.03, 0.03, 0.1, 0.1]]).repeat(500, 1)
    c, e = noised_references(center, lrtb, 0.4, 0.3, generator=g)
    half = torch.stack([lrtb[:, 0] + lrtb[:, 1], lrtb[:, 2] + lrtb[:, 3]], -1) / 2
    shift = (c - center).abs()
    assert (shift <= 0.4 * half + 1e-6).all()
    # the noise uses its range (not a constant offset)
    assert (shift > 0.3 * half).any(0).all() and (shift < 0.05 * half).any(0).all()
    ratio = e / lrtb
    assert (ratio >= 0.7 - 1e-6).all() and (ratio <= 1.3 + 1e-6).all()
    # without noise: the references themselves (clamped to the sigmoid range)
    c0, e0 = noised_references(center, lrtb, 0.0, 0.0)
    assert torch.allclose(c0, center) and torch.allclose(e0, lrtb)
    c1, e1 = noised_references(torch.tensor([[1.2, -0.1]]), torch.tensor([[-0.1, 0.2, 0.3,
                                                                           2.0]]), 0, 0)
    assert c1.min() > 0 and c1.max() < 1 and e1.min() > 0 and e1.max() < 1


def test_attn_mask_isolates_matching_queries_and_groups():
    m = denoising_attn_mask(3, 2, 2)
    assert m.shape == (7, 7) and m.dtype == torch.bool
    assert not m[:3, :3].any() and m[:3, 3:].all()  # matching: only each other
    assert not m[3:5, :5].any() and m[3:5, 5:].all()  # group 0: matching + itself
    assert not m[5:, :3].any() and m[5:, 3:5].all() and not m[5:, 5:].any()


def test_self_attention_mask_equals_attention_over_the_allowed_keys():
    torch.manual_seed(0)
    attn = EfficientMultiheadAttention(embed_dims=16, num_heads=2).eval()
    x = torch.randn(2, 7, 16)
    pos = torch.randn(2, 7, 16)
    mask = denoising_attn_mask(3, 2, 2)
    for keep in (False, True):  # SDPA path and the explicit-weights path
        attn.keep_attn_weights = keep
        out = attn(x, query_pos=pos, key_pos=pos, attn_mask=mask)
        alone = attn(x[:, :3], query_pos=pos[:, :3], key_pos=pos[:, :3])
        assert torch.allclose(out[:, :3], alone, atol=1e-6)
        idx = [0, 1, 2, 5, 6]  # group 1 sees the matching queries and itself
        sub = attn(x[:, idx], query_pos=pos[:, idx], key_pos=pos[:, idx],
                   attn_mask=denoising_attn_mask(3, 1, 2))
        assert torch.allclose(out[:, 5:], sub[:, 3:], atol=1e-6)


def test_matching_losses_do_not_see_the_denoising_queries():
    """The denoising queries change nothing for the matched ones: the same weights give
    the same matching losses with and without them (the mask isolates the matching
    queries in the self-attention; every other layer is per query), plus dn.* losses."""
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    base = _model()
    dn = _model(denoising=dict(num_groups=2))
    got = extra_query_losses(base, dn, batch, 'dn')
    for k in ('dn.loss_cls', 'dn.loss_center', 'dn.loss_depth', 'dn.loss_kpt',
              'd0.dn.loss_center'):
        assert k in got and torch.isfinite(got[k]), k


def test_denoising_queries_reconstruct_their_own_objects():
    """The fixed assignment: slot j of each group holds object j % n of its image, its
    reference is that object's centre (zero noise) and its cell the one under it."""
    model = _model(denoising=dict(num_groups=2, center_noise=0.0, extent_noise=0.0))
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    model.train()
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    gts = model.bbox_head._collect_gt(data['data_samples'])
    metas = [ds.metainfo for ds in data['data_samples']]
    head_in, _ = model._run(data['inputs'], data['data_samples'], gts=gts)
    dense = head_in['dense_outs']
    dn = model.proposal_head.denoising_queries(dense, gts, metas, num_groups=2,
                                               center_noise=0.0, extent_noise=0.0)
    assert dn['group_size'] == 3 and dn['query'].shape[:2] == (2, 6)
    assert dn['b_idx'].tolist() == [0] * 6 + [1] * 6
    assert dn['g_idx'].tolist() == [0, 1, 2, 0, 1, 2] + [0] * 6
    for b, q, g in zip(dn['b_idx'], dn['q_idx'], dn['g_idx']):
        c = gts[b]['center'][g].clamp(1e-4, 1 - 1e-4)
        assert torch.allclose(dn['reference_points'][b, q], c, atol=1e-6)
    # the decoder got the selected queries and then the denoising ones
    assert head_in['dn']['num_matching'] == model.num_queries
    assert head_in['hidden_states'].shape[2] == model.num_queries + 2 * 3
    for v in head_in['proposals'].values():
        assert v.shape[1] == model.num_queries + 2 * 3


def test_frames_without_objects():
    # one frame without objects: its denoising queries are background (class loss only)
    model = _model(denoising=dict())
    losses = _losses(model, make_fake_batch(2, HW, num_objects=(2, 0), seed=5))
    assert all(torch.isfinite(v) for k, v in losses.items() if 'loss' in k)
    assert 'dn.loss_cls' in losses
    # a batch without any object: no denoising queries at all
    losses = _losses(model, make_fake_batch(2, HW, num_objects=(0, 0), seed=5))
    assert not any('dn.' in k for k in losses)
    assert all(torch.isfinite(v) for k, v in losses.items() if 'loss' in k)


def test_test_time_is_unchanged():
    batch = make_fake_batch(1, HW, num_objects=(2, ), seed=2)
    base = _model()
    dn = _model(denoising=dict(num_groups=3))
    assert_same_test_outputs(base, dn, batch)


def test_bad_settings_are_refused():
    assert check_denoising_cfg(None) is None
    assert check_denoising_cfg(dict()) == dict(num_groups=1, center_noise=0.4,
                                               extent_noise=0.4, loss_weight=1.0)
    for bad, msg in ((dict(num_groups=0), 'num_groups'), (dict(extent_noise=1.0),
                                                         'extent_noise'),
                     (dict(center_noise=float('nan')), 'center_noise'),
                     (dict(loss_weight=0), 'loss_weight'), (dict(groups=2), 'unknown')):
        with pytest.raises(ValueError, match=msg):
            check_denoising_cfg(bad)
    with pytest.raises(ValueError, match='refine_proposals'):
        _model(denoising=dict(), refine=False)

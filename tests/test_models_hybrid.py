"""Hybrid matching (``MonoGAE(one_to_many=...)``, monogae.models.hybrid): the mask, the
repeated targets, the isolation of the one-to-one queries, the one-to-many losses."""
import copy
import os.path as osp

import pytest
import torch
from mmengine import Config

import monogae.models  # noqa: F401
from monogae.models.hybrid import check_one_to_many_cfg, hybrid_attn_mask, repeat_targets
from monogae.models.testing import (assert_same_test_outputs, build_seeded,
                                    extra_query_losses, make_fake_batch, train_losses)

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
SMALL = osp.join(ROOT, 'configs', '_base_', 'models', 'monogae_r18_small.py')
HW = (64, 128)

pytestmark = pytest.mark.usefixtures('one_thread')


def _model(one_to_many=None, refine=True, denoising=None, seed=0):
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.update(num_queries=10, ground_prior='denorm', one_to_many=one_to_many,
               denoising=denoising,
               proposal_head=dict(type='DenseProposalHead', reg_radius=1))
    cfg.bbox_head.update(depth_from_ground='pred', refine_proposals=refine,
                         with_keypoints=True)
    return build_seeded(cfg, seed)


def test_attn_mask_separates_the_two_sets():
    m = hybrid_attn_mask(3, 4)
    assert m.shape == (7, 7) and m.dtype == torch.bool
    assert not m[:3, :3].any() and m[:3, 3:].all()
    assert not m[3:, 3:].any() and m[3:, :3].all()


def test_repeat_targets_repeats_every_object_field():
    gt = dict(labels=torch.tensor([2, 0]), center=torch.rand(2, 2),
              kpt=torch.rand(2, 16), scalar=torch.tensor(1.0), meta='x')
    rep = repeat_targets([gt, dict(labels=torch.zeros(0, dtype=torch.long),
                                   center=torch.zeros(0, 2))], 3)
    assert rep[0]['labels'].tolist() == [2, 0, 2, 0, 2, 0]
    assert torch.equal(rep[0]['center'][4], gt['center'][0])
    assert rep[0]['kpt'].shape == (6, 16)
    assert rep[0]['scalar'] is gt['scalar'] and rep[0]['meta'] == 'x'
    assert rep[1]['center'].shape == (0, 2)


def test_one_to_one_losses_do_not_see_the_one_to_many_set():
    """The same weights give the same one-to-one losses with and without the second
    set (the mask isolates it; every other layer is per query), plus o2m.* losses
    that train the decoder and match each object several times."""
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    base = _model()
    hyb = _model(one_to_many=dict(num_queries=12, repeat=3))
    got = extra_query_losses(base, hyb, batch, 'o2m')
    for k in ('o2m.loss_cls', 'o2m.loss_center', 'o2m.loss_depth', 'o2m.loss_kpt',
              'd0.o2m.loss_center'):
        assert k in got and torch.isfinite(got[k]), k


def test_one_to_many_matches_every_copy():
    """4 objects repeated 3 times against 12 queries: 12 positives in the o2m set."""
    model = _model(one_to_many=dict(num_queries=12, repeat=3))
    head = model.bbox_head
    seen = {}
    orig = head.loss_matched

    def spy(layer_out, b_idx, q_idx, g_idx, gts, metas, **kw):
        seen.setdefault(layer_out['cls'].shape[1], []).append(len(b_idx))
        return orig(layer_out, b_idx, q_idx, g_idx, gts, metas, **kw)

    head.loss_matched = spy
    train_losses(model, make_fake_batch(2, HW, num_objects=(3, 1), seed=3))
    n_layers = model.decoder.num_layers
    assert seen[12] == [3 * 4] * n_layers  # one-to-many: every copy matched
    assert seen[10] == [4] * n_layers  # one-to-one: each object once


def test_test_time_is_unchanged_and_empty_batches_work():
    batch = make_fake_batch(1, HW, num_objects=(2, ), seed=2)
    base = _model()
    hyb = _model(one_to_many=dict(num_queries=15))
    assert_same_test_outputs(base, hyb, batch)
    hyb.train()
    losses = train_losses(hyb, make_fake_batch(2, HW, num_objects=(0, 0), seed=5))
    assert 'o2m.loss_cls' in losses
    assert all(torch.isfinite(v) for k, v in losses.items() if 'loss' in k)


def test_bad_settings_are_refused():
    assert check_one_to_many_cfg(None) is None
    assert check_one_to_many_cfg(dict()) == dict(num_queries=150, repeat=4,
                                                 loss_weight=1.0)
    for bad, msg in ((dict(num_queries=0), 'num_queries'), (dict(repeat=0), 'repeat'),
                     (dict(loss_weight=0), 'loss_weight'), (dict(groups=2), 'unknown')):
        with pytest.raises(ValueError, match=msg):
            check_one_to_many_cfg(bad)
    with pytest.raises(ValueError, match='refine_proposals'):
        _model(one_to_many=dict(), refine=False)
    with pytest.raises(ValueError, match='denoising'):
        _model(one_to_many=dict(), denoising=dict())

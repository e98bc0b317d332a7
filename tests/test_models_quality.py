"""The quality branch (MonoGAEHead(with_quality=True)): its 3D IoU target, its loss and
the test-time scores; ``aligned_iou_3d`` against the evaluation's 3D overlaps."""
import copy
import math
import os.path as osp

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine import Config

import monogae.models  # noqa: F401
from monogae.evaluation.overlaps import aligned_iou_3d, d3_box_overlap
from monogae.models.testing import make_fake_batch

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
HW = (64, 128)

pytestmark = pytest.mark.usefixtures('one_thread')


def _boxes(n, seed):
    g = torch.Generator().manual_seed(seed)
    loc = torch.randn(n, 3, generator=g) * 2 + torch.tensor([0.0, 1.5, 30.0])
    dims = torch.rand(n, 3, generator=g) * 3 + 0.5
    ry = torch.rand(n, 1, generator=g) * 2 * math.pi - math.pi
    return torch.cat([loc, dims, ry], 1)


def test_aligned_iou_3d_is_the_diagonal_of_the_evaluation_overlaps():
    a = _boxes(40, 0)
    b = a + torch.randn(40, 7, generator=torch.Generator().manual_seed(1)) * \
        torch.tensor([0.5, 0.1, 0.7, 0.3, 0.1, 0.2, 0.4])
    b[:, 3:6] = b[:, 3:6].abs() + 0.1
    want = np.diag(d3_box_overlap(a.numpy(), b.numpy()))
    got = aligned_iou_3d(a, b).numpy()
    assert np.abs(got - want).max() < 1e-5
    assert 0.05 < got.mean() < 0.95  # the pairs overlap partly
    assert torch.allclose(aligned_iou_3d(a, a), torch.ones(40), atol=1e-5)
    far = a.clone()
    far[:, 2] += 50.0
    assert aligned_iou_3d(a, far).abs().max() == 0
    # a box moved up by its own height shares no volume (camera y points down)
    up = a.clone()
    up[:, 1] -= a[:, 4]
    assert aligned_iou_3d(a, up).abs().max() < 1e-6
    assert aligned_iou_3d(a[:0], a[:0]).shape == (0,)
    with pytest.raises(ValueError, match='aligned_iou_3d'):
        aligned_iou_3d(a, a[:, :5])


def _model(**head):
    cfg = copy.deepcopy(Config.fromfile(osp.join(ROOT, 'configs',
                                                 'monogae_r18_synthetic.py')).model)
    cfg.num_queries = 20
    cfg.bbox_head.update(with_quality=True, **head)
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.init_weights()
    return model


def _perfect_predictions(head, gt):
    """Matched predictions (P, ...) equal to the encoded targets of ``gt``."""
    n, k = len(gt['labels']), head.num_angle_bins
    cls = torch.full((n, k), -10.0)
    cls[torch.arange(n), gt['alpha_bin']] = 10.0
    res = torch.zeros(n, k)
    res[torch.arange(n), gt['alpha_bin']] = gt['alpha_res']
    return dict(center=gt['center'].clone(), lrtb=gt['lrtb'].clone(),
                depth=gt['depth'].clone(),
                dim_res=gt['dims'] - head.mean_size[gt['labels']],
                angle_cls=cls, angle_res=res)


def test_matched_iou_3d_is_one_for_the_targets_and_follows_a_depth_error():
    from monogae.models.coder import bin_to_angle, decode_boxes
    model = _model()
    head = model.bbox_head
    batch = make_fake_batch(2, HW, num_objects=(4, 3), seed=2)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    metas = [ds.metainfo for ds in data['data_samples']]
    gts = head._collect_gt(data['data_samples'])
    for b, gt in enumerate(gts):
        sel = _perfect_predictions(head, gt)
        b_idx = torch.full((len(gt['labels']),), b, dtype=torch.long)
        iou = head.matched_iou_3d(sel, gt, b_idx, metas)
        # (near-coincident boxes: mmcv's polygon kernel alone gave 0.40 for one)
        assert torch.allclose(iou, torch.ones_like(iou), atol=1e-3), iou
        # 0.2 m deeper (decode_boxes keeps the projected centre): the evaluation's 3D
        # overlap of the decoded box with the object's
        sel['depth'] = sel['depth'] + 0.2
        iou = head.matched_iou_3d(sel, gt, b_idx, metas)
        cam = torch.as_tensor(metas[b]['cam2img'], dtype=torch.float32)
        alpha = bin_to_angle(gt['alpha_bin'], gt['alpha_res'], head.num_angle_bins)
        dec = decode_boxes(sel['center'], sel['lrtb'], sel['depth'], gt['dims'], alpha,
                           cam, metas[b]['img_shape'])[0]
        want = np.diag(d3_box_overlap(dec.numpy(), gt['bboxes_3d'].numpy()))
        assert np.abs(iou.numpy() - want).max() < 1e-4
        assert (iou < 0.95).all() and (iou > 0.05).all(), iou


def test_quality_loss_trains_the_quality_branch_only_and_scores_use_it():
    model = _model()
    model.train()
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    losses = model.loss(data['inputs'], data['data_samples'])
    assert 'loss_quality' in losses and 'd0.loss_quality' in losses
    assert 'enc.loss_quality' not in losses  # the dense head has no quality output
    q = losses['loss_quality']
    assert torch.isfinite(q) and q > 0
    q.backward()
    head = model.bbox_head
    last = head.quality_branches[-1].layers[-1]
    assert last.weight.grad is not None and last.weight.grad.abs().sum() > 0
    # the target is detached: no gradient into the box branches through it
    for branch in (head.depth_branches, head.reg_branches, head.dim_branches,
                   head.angle_branches):
        for p in branch.parameters():
            assert p.grad is None or p.grad.abs().sum() == 0
    # test time: scores x sigmoid(quality) unless quality_score=False
    model.eval()
    data = model.data_preprocessor(copy.deepcopy(batch), False)
    metas = [ds.metainfo for ds in data['data_samples']]
    with torch.no_grad():
        head_in, _ = model._run(data['inputs'], data['data_samples'])
        head_in.pop('dense_outs')
        outs = head(**head_in, last_only=True, batch_img_metas=metas)
    outs = {k: v[-1] for k, v in outs.items()}
    outs['cls'][:] = -10.0
    outs['cls'][:, 0, 0] = 3.0
    outs['quality'][:] = -1.0
    head.test_cfg = dict(max_per_img=5, score_thr=0.0)
    with_q = head.predict_by_feat(outs, metas)[0][0]
    head.test_cfg = dict(max_per_img=5, score_thr=0.0, quality_score=False)
    plain = head.predict_by_feat(outs, metas)[0][0]
    i = with_q.query_index.tolist().index(0)
    j = plain.query_index.tolist().index(0)
    assert float(with_q.scores_3d[i]) == pytest.approx(
        float(plain.scores_3d[j]) * float(torch.sigmoid(torch.tensor(-1.0))), rel=1e-5)

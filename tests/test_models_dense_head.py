"""DenseProposalHead (dense supervision of the encoder tokens + query selection) and the
calibrated-plane prior of the ground map: targets, selection, losses, predictions."""
import copy
import os.path as osp

import pytest
import torch
from mmdet3d.registry import MODELS
from mmengine import Config

import monogae.models  # noqa: F401
from monogae.models.coder import wrap_angle
from monogae.models.testing import (build_seeded, ground_branch_outputs, make_fake_batch,
                                     train_losses)

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
SMALL = osp.join(ROOT, 'configs', '_base_', 'models', 'monogae_r18_small.py')
HW = (64, 128)


pytestmark = pytest.mark.usefixtures('one_thread')


def _model(proposal=True, prior='denorm', depth='denorm', seed=0, **head_kw):
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.num_queries = 20
    cfg.bbox_head.depth_from_ground = depth
    if proposal:
        cfg.proposal_head = dict(type='DenseProposalHead', **head_kw)
    cfg.ground_prior = prior
    torch.manual_seed(seed)
    model = MODELS.build(cfg)
    model.init_weights()
    return model


def _head_gts(model, batch):
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    return data, model.bbox_head._collect_gt(data['data_samples'])


def test_heatmap_peaks_and_regression_cells_at_the_projected_centres():
    model = _model(reg_radius=1)
    batch = make_fake_batch(2, HW, num_objects=(3, 0), seed=1)
    data, gts = _head_gts(model, batch)
    metas = [ds.metainfo for ds in data['data_samples']]
    h, w = HW[0] // 8, HW[1] // 8
    dense = dict(cls=torch.zeros(2, h * w, 3), grid=(h, w), stride=(8.0, 8.0))
    heat, b_idx, c_idx, g_idx = model.proposal_head.targets(gts, dense, metas)
    assert heat.shape == (2, h * w, 3)
    gt = gts[0]
    uv = gt['center'] * torch.tensor([HW[1], HW[0]], dtype=torch.float32)
    for j in range(len(gt['labels'])):
        ix = int(uv[j, 0] // 8)
        iy = int(uv[j, 1] // 8)
        # the Gaussian peaks (1.0) at the cell holding the projected centre
        assert heat[0, iy * w + ix, int(gt['labels'][j])] == pytest.approx(1.0)
        cells = set(c_idx[(b_idx == 0) & (g_idx == j)].tolist())
        # 3x3 neighbourhood (clipped at the border) carries the regression targets
        expect = {(iy + dy) * w + ix + dx for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                  if 0 <= iy + dy < h and 0 <= ix + dx < w}
        assert cells == expect
    assert heat[1].max() == 0 and not bool((b_idx == 1).any())  # the empty frame
    # radius 0: exactly one regression cell per object
    model.proposal_head.reg_radius = 0
    _, b0, _, _ = model.proposal_head.targets(gts, dense, metas)
    assert len(b0) == sum(len(g['labels']) for g in gts)


def _reference_targets(head, gts, dense, metas):
    """The targets object by object with mmdet's ``gen_gaussian_target`` (the loop
    that ``DenseProposalHead.targets`` replaces)."""
    from mmdet.models.utils.gaussian_target import gaussian_radius, gen_gaussian_target
    h, w = dense['grid']
    sx, sy = dense['stride']
    heat = dense['cls'].new_zeros((len(gts), head.num_classes, h, w))
    b_idx, c_idx, g_idx = [], [], []
    r = head.reg_radius
    for b, (gt, meta) in enumerate(zip(gts, metas)):
        n = len(gt['labels'])
        if n == 0:
            continue
        img_h, img_w = meta['img_shape'][:2]
        uv = gt['center'] * gt['center'].new_tensor([float(img_w), float(img_h)])
        ix = (uv[:, 0] / sx).floor().long().clamp(0, w - 1)
        iy = (uv[:, 1] / sy).floor().long().clamp(0, h - 1)
        box = gt['bboxes_2d']
        bw = ((box[:, 2] - box[:, 0]) / sx).clamp(min=0)
        bh = ((box[:, 3] - box[:, 1]) / sy).clamp(min=0)
        for j in range(n):
            rad = max(0, int(gaussian_radius((float(bh[j]), float(bw[j])),
                                             head.min_overlap)))
            gen_gaussian_target(heat[b, int(gt['labels'][j])], [int(ix[j]), int(iy[j])],
                                rad)
        for j in range(n):
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    x, y = int(ix[j]) + dx, int(iy[j]) + dy
                    if 0 <= x < w and 0 <= y < h:
                        b_idx.append(b)
                        c_idx.append(y * w + x)
                        g_idx.append(j)
    return heat.flatten(2).transpose(1, 2), b_idx, c_idx, g_idx


@pytest.mark.parametrize('reg_radius', [0, 1, 2])
def test_targets_are_mmdets_per_object_gaussians_bitwise(reg_radius):
    """All frames drawn at once (draw_gaussian_targets, one scatter) give the heatmaps
    of mmdet's gen_gaussian_target called object by object, bit for bit, with
    overlapping Gaussians of several radii, centres clamped at the border, frames of
    different sizes and an empty frame; the regression cells in the same order."""
    model = _model(reg_radius=reg_radius)
    head = model.proposal_head
    batch = make_fake_batch(3, HW, num_objects=(9, 0, 14), seed=3, depth_range=(4., 40.))
    data, gts = _head_gts(model, batch)
    metas = [dict(ds.metainfo) for ds in data['data_samples']]
    metas[2]['img_shape'] = (HW[0] - 9, HW[1] - 21)  # a smaller unpadded frame
    # centres beyond the border (clamped) and a very large box (radius > grid)
    gts[2]['center'][0] = torch.tensor([1.05, -0.1])
    gts[2]['bboxes_2d'][1] = torch.tensor([-40., -30., 300., 200.])
    h, w = HW[0] // 4, HW[1] // 4
    dense = dict(cls=torch.zeros(3, h * w, 3), grid=(h, w), stride=(4.0, 4.0))
    heat, b_idx, c_idx, g_idx = head.targets(gts, dense, metas)
    ref_heat, rb, rc, rg = _reference_targets(head, gts, dense, metas)
    assert torch.equal(heat, ref_heat)
    assert (heat > 0).sum() > 50 and heat.max() == 1.0
    assert b_idx.tolist() == rb and c_idx.tolist() == rc and g_idx.tolist() == rg
    # no object at all: empty heatmaps and assignments
    empty = [dict(g, labels=g['labels'][:0], center=g['center'][:0],
                  bboxes_2d=g['bboxes_2d'][:0]) for g in gts]
    heat0, b0, c0, g0 = head.targets(empty, dense, metas)
    assert heat0.shape == heat.shape and heat0.abs().sum() == 0
    assert len(b0) == len(c0) == len(g0) == 0


def test_query_selection_takes_local_maxima_in_score_order():
    model = _model()
    head = model.proposal_head
    h, w = 4, 6
    cls = torch.full((1, h * w, 3), -8.0)
    cls[0, 1 * w + 1, 0] = 3.0          # a peak
    cls[0, 1 * w + 2, 0] = 2.0          # its neighbour: suppressed by the max-pool
    cls[0, 3 * w + 5, 2] = 1.0          # another peak, other class
    dense = dict(cls=cls, grid=(h, w), center=torch.rand(1, h * w, 2),
                 lrtb=torch.rand(1, h * w, 4), feat=torch.randn(1, h * w, head.embed_dims))
    sel = head.select_queries(dense, num_queries=3)
    assert sel['query_index'][0, :2].tolist() == [1 * w + 1, 3 * w + 5]
    assert 1 * w + 2 not in sel['query_index'][0].tolist()
    assert torch.allclose(sel['reference_points'][0, 0], dense['center'][0, 1 * w + 1])
    assert sel['query'].shape == (1, 3, head.embed_dims)
    assert sel['query_pos'].shape == (1, 3, head.embed_dims)
    scores = head.local_maxima(cls, (h, w))
    assert scores[0, 1 * w + 2, 0] == 0 and scores[0, 1 * w + 1, 0] > 0.9


def test_two_stage_losses_gradients_and_both_outputs():
    model = _model(reg_radius=1, fuse_levels=(0, 1, 2))
    model.train()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 1e-2)
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    losses = model.loss(data['inputs'], data['data_samples'])
    for key in ('enc.loss_heatmap', 'enc.loss_center', 'enc.loss_bbox', 'enc.loss_depth',
                'enc.loss_angle', 'enc.loss_dim', 'loss_cls', 'loss_ground'):
        assert key in losses and torch.isfinite(losses[key]), key
    total = sum(v for k, v in losses.items() if 'loss' in k)
    total.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing
    assert not hasattr(model, 'query_embedding')  # queries come from the encoder
    model.eval()
    with torch.no_grad():
        data = model.data_preprocessor(copy.deepcopy(batch), False)
        for output in ('decoder', 'dense'):
            model.test_cfg = dict(max_per_img=10, score_thr=0.0, output=output)
            model.bbox_head.test_cfg = model.test_cfg
            out = model.predict(data['inputs'], data['data_samples'])
            inst = out[0].pred_instances_3d
            assert len(inst) == 10
            assert 'depth_direct' in inst and 'depth_ground' in inst
            assert torch.isfinite(inst.bboxes_3d.tensor).all()


def test_targets_are_encoded_once_per_training_step(monkeypatch):
    model = _model(reg_radius=1)
    model.train()
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    calls = []
    real = model.bbox_head._collect_gt
    monkeypatch.setattr(model.bbox_head, '_collect_gt',
                        lambda samples: calls.append(1) or real(samples))
    losses = model.loss(data['inputs'], data['data_samples'])
    assert 'enc.loss_heatmap' in losses and 'loss_cls' in losses
    assert len(calls) == 1


def test_depth_score_and_nms_at_test_time():
    model = _model(reg_radius=1)
    model.eval()
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    data = model.data_preprocessor(copy.deepcopy(batch), False)
    metas = [ds.metainfo for ds in data['data_samples']]
    with torch.no_grad():
        head_in, _ = model._run(data['inputs'], data['data_samples'])
        head_in.pop('dense_outs')
        outs = model.bbox_head(**head_in, last_only=True, batch_img_metas=metas)
    outs = {k: v[-1] for k, v in outs.items()}
    nq = outs['cls'].shape[1]
    # query 1 duplicates query 0 (same box, lower score, uncertain depth)
    for key in ('center', 'lrtb', 'depth', 'dim_res', 'angle_cls', 'angle_res'):
        outs[key][:, 1] = outs[key][:, 0]
    outs['cls'][:] = -10.0
    outs['cls'][:, 0, 0], outs['cls'][:, 1, 0] = 3.0, 2.0
    outs['depth_log_var'][:] = 0.0
    outs['depth_log_var'][:, 1] = -3.0  # sigma 0.05 m
    head = model.bbox_head
    head.test_cfg = dict(max_per_img=nq, score_thr=0.0)
    plain = head.predict_by_feat(outs, metas)[0][0]
    assert plain.scores_3d[0] == pytest.approx(torch.sigmoid(torch.tensor(3.0)))
    head.test_cfg = dict(max_per_img=nq, score_thr=0.0, depth_score=True)
    ranked = head.predict_by_feat(outs, metas)[0][0]
    s0 = torch.sigmoid(torch.tensor(3.0)) * torch.exp(torch.tensor(-1.0))
    s1 = torch.sigmoid(torch.tensor(2.0)) * torch.exp(-torch.exp(torch.tensor(-3.0)))
    got = dict(zip(ranked.query_index.tolist(), ranked.scores_3d.tolist()))
    assert got[0] == pytest.approx(float(s0), rel=1e-5)
    assert got[1] == pytest.approx(float(s1), rel=1e-5)
    # a number scales sigma: exp(-2 sigma)
    head.test_cfg = dict(max_per_img=nq, score_thr=0.0, depth_score=2.0)
    got2 = dict(zip(*(t.tolist() for t in (lambda r: (r.query_index, r.scores_3d))(
        head.predict_by_feat(outs, metas)[0][0]))))
    s0_2 = torch.sigmoid(torch.tensor(3.0)) * torch.exp(torch.tensor(-2.0))
    assert got2[0] == pytest.approx(float(s0_2), rel=1e-5)
    head.test_cfg = dict(max_per_img=nq, score_thr=0.0, nms_iou_thr=0.7)
    kept = head.predict_by_feat(outs, metas)[0][0]
    assert 0 in kept.query_index.tolist() and 1 not in kept.query_index.tolist()
    assert len(kept) < len(plain)


def test_ground_prior_starts_at_the_calibrated_plane_and_follows_it():
    model = _model(proposal=False)
    batch = make_fake_batch(2, HW, num_objects=(2, 1), seed=0, cam_height=7.5)
    # a pitched, rolled camera on the second frame
    tilted = torch.tensor([0.05, -0.97, -0.2, 5.0])
    tilted[:3] /= tilted[:3].norm()
    batch['data_samples'][1].set_metainfo(dict(denorm=tilted.tolist()))
    data, feats, prior, gmap = ground_branch_outputs(model, batch)
    # a fresh predictor outputs ~0: the map equals each frame's plane everywhere
    assert torch.allclose(gmap[0].mean((1, 2)), torch.tensor([0, -1.0, 0, 7.5]), atol=0.05)
    assert torch.allclose(gmap[1].mean((1, 2)), tilted, atol=0.05)
    with pytest.raises(ValueError, match='ground_prior'):
        _model(proposal=False, prior='lidar')
    ds = copy.deepcopy(data['data_samples'])
    meta = dict(ds[0].metainfo)
    meta.pop('denorm')
    ds[0].set_metainfo(meta)
    del ds[0].denorm  # metainfo keys are attributes of the data sample
    # inference without calibration falls back to the fixed default plane (logged);
    # training without it is an error
    planes = model.ground_prior_planes(ds, feats[0])
    assert torch.allclose(planes[0], torch.tensor([0.0, -1.0, 0.0, 5.0]))
    assert torch.allclose(planes[1], tilted, atol=1e-6)
    model.train()
    with pytest.raises(KeyError, match='denorm'):
        model.ground_prior_planes(ds, feats[0])


@pytest.mark.parametrize('fine', [False, True])
def test_paper_config_two_stage_option_builds_and_trains_one_step(fine):
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r50_two_stage.py'))
    if fine:  # the README's stride-4 option of the paper config
        cfg.merge_from_dict({'model.backbone.out_indices': (0, 1, 2, 3),
                             'model.fine_feature_index': 0,
                             'model.proposal_head.fine_channels': 256,
                             'model.decoder_fine_level': True})
    model_cfg = copy.deepcopy(cfg.model)
    model_cfg.backbone.init_cfg = None  # nothing is downloaded in tests
    model = MODELS.build(model_cfg)
    model.init_weights()
    assert model.proposal_head is not None and model.ground_prior == 'denorm'
    assert (model.proposal_head.fine_channels == 256) == fine
    assert model.decoder_fine_level == fine
    assert model.decoder.layers[0].cross_attn.num_levels == 4 + fine
    assert model.num_queries == 100 and model.decoder.num_layers == 3
    model.train()
    batch = make_fake_batch(1, HW, num_objects=(2, ), seed=0)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    losses = model.loss(data['inputs'], data['data_samples'])
    assert 'enc.loss_heatmap' in losses and all(
        torch.isfinite(v).all() for k, v in losses.items() if 'loss' in k)


def test_cnn_autocast_bf16_keeps_float32_features_and_finite_losses():
    model = _model(proposal=False, prior=None, depth=None)
    model.cnn_autocast = 'bf16'
    batch = make_fake_batch(1, HW, num_objects=(2, ), seed=0)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    feats = model.extract_feat(data['inputs'])
    assert all(f.dtype == torch.float32 for f in feats)
    ref = _model(proposal=False, prior=None, depth=None)
    ref_feats = ref.extract_feat(data['inputs'])
    # same weights (same seed): bf16 rounding only
    rel = (feats[0] - ref_feats[0]).abs().mean() / ref_feats[0].abs().mean()
    assert 0 < rel < 0.05
    model.train()
    losses = model.loss(data['inputs'], data['data_samples'])
    assert all(torch.isfinite(v).all() for k, v in losses.items() if 'loss' in k)
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.cnn_autocast = 'fp16'
    with pytest.raises(ValueError, match='cnn_autocast'):
        MODELS.build(cfg)


@pytest.mark.parametrize('pitch_deg,roll_deg', [(0.0, 0.0), (15.0, 1.5)])
def test_ground_depth_candidate_is_exact_for_boxes_on_a_pitched_plane(pitch_deg, roll_deg):
    """The ray through the projected gravity centre (mmdet3d's: bottom centre - h/2 along
    the camera's y) meets the raised plane at that centre's depth."""
    import numpy as np
    from monogae.ground import pose_to_plane
    head = _model(depth='denorm').bbox_head
    plane = pose_to_plane(6.0, pitch_deg, roll_deg, degrees=True)
    cam = np.array([[500., 0, 240, 0], [0, 500., 135, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    rng = np.random.default_rng(0)
    x, z = rng.uniform(-8, 8, 6), rng.uniform(10, 80, 6)
    y = -(plane[3] + plane[0] * x + plane[2] * z) / plane[1]
    h = rng.uniform(1.4, 3.5, 6)
    grav = np.stack([x, y - h / 2, z], 1)
    uv = grav @ cam[:3, :3].T
    uv = uv[:, :2] / uv[:, 2:]
    center = torch.tensor(uv / [480.0, 288.0], dtype=torch.float32)[None, None]
    metas = [dict(img_shape=(288, 480), cam2img=cam.tolist(), denorm=plane.tolist())]
    depth, valid = head.ground_depth(center, torch.tensor(h, dtype=torch.float32)[None, None],
                                     metas)
    assert valid.all()
    np.testing.assert_allclose(depth[0, 0].numpy(), z, rtol=1e-4)


def test_thresholds_apply_to_the_class_probability_with_depth_score():
    from mmengine.structures import InstanceData
    from monogae.models.head import threshold_scores
    model = _model(reg_radius=1)
    model.eval()
    model.test_cfg = dict(max_per_img=10, score_thr=0.0, depth_score=True)
    model.bbox_head.test_cfg = model.test_cfg
    batch = make_fake_batch(1, HW, num_objects=(3, ), seed=3)
    data = model.data_preprocessor(copy.deepcopy(batch), False)
    with torch.no_grad():
        inst = model.predict(data['inputs'], data['data_samples'])[0].pred_instances_3d
    assert 'cls_scores' in inst
    assert (inst.scores_3d < inst.cls_scores).all()  # x exp(-sigma), sigma > 0
    assert torch.equal(threshold_scores(inst), inst.cls_scores)
    plain = InstanceData(scores_3d=torch.tensor([0.3]))
    assert torch.equal(threshold_scores(plain), plain.scores_3d)


def _refine_model(seed=0):
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.num_queries = 20
    cfg.bbox_head.depth_from_ground = 'pred'
    cfg.bbox_head.refine_proposals = True
    cfg.proposal_head = dict(type='DenseProposalHead', reg_radius=1)
    cfg.ground_prior = 'denorm'
    torch.manual_seed(seed)
    model = MODELS.build(cfg)
    model.init_weights()
    return model


def test_refine_proposals_starts_at_the_dense_predictions_and_trains():
    model = _refine_model()
    model.eval()
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    with torch.no_grad():
        # dense predictions far from their initial values: a base worth following
        conv = model.proposal_head.out_conv
        conv.bias.add_(torch.randn_like(conv.bias))
        conv.weight.add_(torch.randn_like(conv.weight) * 0.05)
        data = model.data_preprocessor(copy.deepcopy(batch), False)
        head_in, _ = model._run(data['inputs'], data['data_samples'])
        dense = head_in.pop('dense_outs')
        outs = model.bbox_head(**head_in,
                               batch_img_metas=[ds.metainfo for ds in data['data_samples']])
    sel = model.proposal_head.select_queries(dense, model.num_queries)
    q = sel['query_index']

    def at(t):
        return t.gather(1, q[..., None].expand(-1, -1, t.shape[-1])) if t.dim() == 3 \
            else t.gather(1, q)
    # every decoder layer starts (residuals ~0) at the selected cell's dense prediction
    # (the residual layers' weights start at std 1e-3: logits within a few 1e-2)
    for key, atol, rtol in (('cls', 0.1, 0), ('lrtb', 0.01, 0), ('depth_direct', 0, 0.1),
                            ('dim_res', 0.1, 0), ('angle_cls', 0.1, 0),
                            ('angle_res', 0.1, 0), ('center', 1e-3, 0)):
        ref = at(dense[key])
        if key == 'center':
            ref = ref.clamp(1e-4, 1 - 1e-4)  # the reference (a normalised pixel)
        assert ref.abs().max() > 10 * atol, key  # not trivially close to zero
        for layer in range(outs[key].shape[0]):
            assert torch.allclose(outs[key][layer], ref, atol=atol, rtol=rtol), \
                (key, layer, (outs[key][layer] - ref).abs().max())
    # ... and the decoder's cross-attention boxes use the same extents
    assert torch.allclose(sel['reference_lrtb'], at(dense['lrtb']).clamp(1e-4, 1 - 1e-4))
    # trains: finite losses, gradients for every parameter
    model.train()
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    losses = model.loss(data['inputs'], data['data_samples'])
    total = sum(v for k, v in losses.items() if 'loss' in k)
    assert torch.isfinite(total)
    total.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing


def test_refine_proposals_without_a_proposal_head_is_an_error():
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.bbox_head.refine_proposals = True
    cfg.proposal_head = None
    with pytest.raises(ValueError, match='refine_proposals'):
        MODELS.build(cfg)


def test_fine_grid_dense_head_predicts_at_stride_4_and_trains():
    """The small config's dense head predicts on the stride-4 grid (its default)."""
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py')).model
    cfg = copy.deepcopy(cfg)
    cfg.num_queries = 20
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.init_weights()
    model.train()
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    head_in, _ = model._run(data['inputs'], data['data_samples'])
    dense = head_in['dense_outs']
    assert dense['grid'] == (HW[0] // 4, HW[1] // 4) and dense['stride'] == (4.0, 4.0)
    assert len(model.extract_feat(data['inputs'])) == model.num_feature_levels
    losses = model.loss(data['inputs'], data['data_samples'])
    total = sum(v for k, v in losses.items() if 'loss' in k)
    total.backward()
    assert torch.isfinite(total)
    for p in model.proposal_head.fine_proj.parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0
    with pytest.raises(ValueError, match='fine_feature_index'):
        bad = copy.deepcopy(cfg)
        bad.proposal_head.fine_channels = None
        MODELS.build(bad)
    # the stride-8 variant (the earlier default) predicts on the encoder's tokens
    coarse = copy.deepcopy(Config.fromfile(osp.join(
        ROOT, 'configs', 'experiments', 'r18_synthetic_stride8.py')).model)
    coarse.num_queries = 20
    model = MODELS.build(coarse)
    model.init_weights()
    model.eval()
    data = model.data_preprocessor(copy.deepcopy(batch), False)
    with torch.no_grad():
        head_in, _ = model._run(data['inputs'], data['data_samples'])
    assert head_in['dense_outs']['grid'] == (HW[0] // 8, HW[1] // 8)
    assert model.fine_feature_index is None and model.proposal_head.fine_channels is None


def test_head_channels_puts_a_3x3_conv_before_the_outputs_and_trains():
    """head_channels: a 3x3 conv (+ ReLU) between the map and the 1x1 outputs; the
    predictions then see their cell's neighbours, the query content stays the map."""
    cfg = copy.deepcopy(Config.fromfile(osp.join(ROOT, 'configs',
                                                 'monogae_r18_synthetic.py')).model)
    cfg.num_queries = 20
    cfg.proposal_head.head_channels = 16
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.init_weights()
    head = model.proposal_head
    conv = head.head_conv[0]
    assert conv.kernel_size == (3, 3) and conv.out_channels == 16
    assert head.out_conv.in_channels == 16
    model.train()
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    head_in, _ = model._run(data['inputs'], data['data_samples'])
    dense = head_in['dense_outs']
    assert dense['grid'] == (HW[0] // 4, HW[1] // 4)
    assert dense['feat'].shape[-1] == head.embed_dims  # the queries' content
    losses = model.loss(data['inputs'], data['data_samples'])
    total = sum(v for k, v in losses.items() if 'loss' in k)
    total.backward()
    assert torch.isfinite(total)
    assert conv.weight.grad is not None and conv.weight.grad.abs().sum() > 0
    # a perturbation of one cell of the map moves the outputs of its neighbours too
    fmap = torch.zeros(1, head.embed_dims, 5, 5)
    out0 = head.out_conv(head.head_conv(fmap))
    fmap[0, :, 2, 2] = 1.0
    out1 = head.out_conv(head.head_conv(fmap))
    assert (out1 - out0)[0, :, 2, 3].abs().sum() > 0
    assert (out1 - out0)[0, :, 0, 0].abs().sum() == 0


def test_keypoint_targets_are_the_projected_corners_around_the_centre():
    """keypoint_targets: the 8 corners of mmdet3d's camera box projected with cam2img,
    minus the projected gravity centre, normalised by (W, H); corners behind the
    camera get no target."""
    from mmdet3d.structures import CameraInstance3DBoxes, points_cam2img
    from monogae.models.head import keypoint_targets
    cam = torch.tensor([[500.0, 0, 320, 0], [0, 500.0, 180, 0], [0, 0, 1, 0],
                        [0, 0, 0, 1]])
    # a box 20 m ahead, 1.5 m below the camera, turned 30 deg; one straddling z = 0
    boxes = torch.tensor([[2.0, 6.0, 20.0, 4.0, 1.5, 1.8, 0.5],
                          [0.0, 1.0, 0.5, 4.0, 1.5, 1.8, 0.0]])
    grav = CameraInstance3DBoxes(boxes, origin=(0.5, 1.0, 0.5)).gravity_center
    c2d = points_cam2img(grav, cam)
    h, w = 360, 640
    kpt, valid = keypoint_targets(boxes, c2d, cam, (h, w))
    assert kpt.shape == (2, 16) and valid.shape == (2, 8)
    corners = CameraInstance3DBoxes(boxes[:1], origin=(0.5, 1.0, 0.5)).corners[0]
    uv = points_cam2img(corners, cam)
    want = (uv - c2d[0]) / torch.tensor([w, h])
    assert torch.allclose(kpt[0].reshape(8, 2), want, atol=1e-6)
    assert valid[0].all()
    # bottom corners (y = box bottom, larger y = lower) project below the top ones
    bottom = corners[:, 1] > boxes[0, 1] - 0.75
    assert (kpt[0].reshape(8, 2)[bottom, 1].min() > kpt[0].reshape(8, 2)[~bottom, 1].max())
    assert not valid[1].all() and valid[1].any()
    assert (kpt[1].reshape(8, 2)[~valid[1]] == 0).all()
    e_kpt, e_valid = keypoint_targets(boxes[:0], c2d[:0], cam, (h, w))
    assert e_kpt.shape == (0, 16) and e_valid.shape == (0, 8)


def _keypoint_model(depth_from_corners=False, **head):
    """The small model with refine_proposals and with_keypoints (plane-map ground
    candidate, calibrated-plane prior)."""
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.num_queries = 20
    cfg.bbox_head.depth_from_ground = 'pred'
    cfg.bbox_head.refine_proposals = True
    cfg.bbox_head.with_keypoints = True
    cfg.bbox_head.depth_from_corners = depth_from_corners
    cfg.bbox_head.update(head)
    cfg.proposal_head = dict(type='DenseProposalHead', reg_radius=1)
    cfg.ground_prior = 'denorm'
    return build_seeded(cfg)


_train_losses = train_losses


def test_keypoints_are_predicted_refined_and_trained_by_both_heads():
    """with_keypoints: the dense head and every decoder layer predict 16 keypoint
    offsets (the decoder's as residuals on the dense ones with refine_proposals), and
    both are trained (enc.loss_kpt, loss_kpt, d0.loss_kpt); the decoded boxes do not
    change."""
    model = _keypoint_model()
    assert model.proposal_head.num_keypoints == 16
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    losses = _train_losses(model, batch)
    for key in ('enc.loss_kpt', 'loss_kpt', 'd0.loss_kpt'):
        assert key in losses and torch.isfinite(losses[key]) and losses[key] > 0, key
    total = sum(v for k, v in losses.items() if 'loss' in k)
    total.backward()
    for name in ('bbox_head.kpt_branches.0.layers.1.weight',
                 'bbox_head.kpt_branches.1.layers.1.weight'):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    # without keypoints: no such loss, no extra outputs
    plain = _refine_model()
    plain.train()
    data = plain.data_preprocessor(copy.deepcopy(batch), True)
    assert not any('kpt' in k for k in plain.loss(data['inputs'], data['data_samples']))


def test_scene_depth_targets_ground_and_nearest_box_and_training():
    """scene_depth_weight: per cell the ray-plane depth of denorm (Eq. 5), the depth
    of the nearest object whose 2D box holds the cell centre, nothing above the
    horizon; the loss trains the dense head's extra channel."""
    model = _model(reg_radius=1, scene_depth_weight=1.0)
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    data, gts = _head_gts(model, batch)
    metas = [ds.metainfo for ds in data['data_samples']]
    model.train()
    head_in, _ = model._run(data['inputs'], data['data_samples'])
    dense = head_in['dense_outs']
    assert dense['scene_log_depth'].shape == dense['cls'].shape[:2]
    z, ok = model.proposal_head.scene_depth_targets(gts, dense, metas)
    h, w = dense['grid']
    sx, sy = dense['stride']
    for b, (gt, meta) in enumerate(zip(gts, metas)):
        K = torch.as_tensor(meta['cam2img'], dtype=torch.float32)[:3, :3]
        a, bb, c, d = (float(v) for v in meta['denorm'])
        boxes = gt['bboxes_2d']
        for cell in range(0, h * w, 7):
            u, v = ((cell % w) + 0.5) * sx, ((cell // w) + 0.5) * sy
            inside = [(float(gt['depth'][j]) if boxes[j, 0] <= u <= boxes[j, 2] and
                       boxes[j, 1] <= v <= boxes[j, 3] else None) for j in range(len(boxes))]
            inside = [x for x in inside if x is not None]
            ray = torch.linalg.solve(K, torch.tensor([u, v, 1.0]))
            ray = ray / ray[2]
            den = a * float(ray[0]) + bb * float(ray[1]) + c
            ground = -d / den if den != 0 else -1.0
            if inside:
                assert bool(ok[b, cell]) and float(z[b, cell]) == pytest.approx(min(inside))
            elif 0.5 < ground < 300:
                assert bool(ok[b, cell])
                assert float(z[b, cell]) == pytest.approx(ground, rel=1e-4)
            else:
                assert not bool(ok[b, cell])
    assert ok.any() and not ok.all()  # the fake frames show some sky
    losses = model.loss(data['inputs'], data['data_samples'])
    loss = losses['enc.loss_scene_depth']
    assert torch.isfinite(loss) and loss > 0
    loss.backward()
    assert model.proposal_head.out_conv.weight.grad[-1].abs().sum() > 0


def test_corner_ground_depth_is_exact_for_true_corners_on_a_pitched_plane():
    """corner_ground_depth: the rays of the 4 true bottom corners (keypoints 2, 3, 6,
    7) meet a pitched, rolled ground plane at the box's bottom corners; their mean's z
    is the gravity centre's depth (camera boxes are upright in the camera's y)."""
    from mmdet3d.structures import CameraInstance3DBoxes, points_cam2img
    from monogae.models.head import keypoint_targets
    model = _keypoint_model(depth_from_corners=False)
    head = model.bbox_head
    cam = torch.tensor([[400.0, 0, 240, 0], [0, 400.0, 144, 0], [0, 0, 1, 0],
                        [0, 0, 0, 1]])
    h, w = 288, 480
    # first a level ground 6 m below the camera (the boxes' bottoms at y = 6)
    boxes = torch.tensor([[2.0, 6.0, 20.0, 4.0, 1.5, 1.8, 0.5],
                          [-3.0, 6.0, 45.0, 4.5, 1.6, 1.9, -1.2]])
    grav = CameraInstance3DBoxes(boxes, origin=(0.5, 1.0, 0.5)).gravity_center
    c2d = points_cam2img(grav, cam)
    kpt, valid = keypoint_targets(boxes, c2d, cam, (h, w))
    center = c2d / torch.tensor([w, h])
    meta = dict(img_shape=(h, w), cam2img=cam.tolist(), denorm=[0.0, -1.0, 0.0, 6.0])
    depth, ok = head.corner_ground_depth(center[None, None], kpt[None, None], [meta])
    assert ok.all()
    assert torch.allclose(depth[0, 0], grav[:, 2], atol=1e-3)
    # then a pitched, rolled plane (normal up: b < 0) as a plane map: the bottom
    # corners moved along the camera's y onto it, their projections as keypoints
    plane = torch.tensor([0.05, -0.97, 0.2, 5.0])
    plane = plane / plane[:3].norm()
    assert float(plane[1]) < 0
    corners = CameraInstance3DBoxes(boxes, origin=(0.5, 1.0, 0.5)).corners
    bottom = corners[:, [2, 3, 6, 7]]  # (N, 4, 3)
    n, d = plane[:3], plane[3]
    t = -(bottom @ n + d) / n[1]
    on_plane = bottom + t[..., None] * torch.tensor([0.0, 1.0, 0.0])
    uv = points_cam2img(on_plane.reshape(-1, 3), cam).reshape(2, 4, 2)
    full = torch.zeros(2, 8, 2)
    full[:, [2, 3, 6, 7]] = (uv - c2d[:, None]) / torch.tensor([w, h])
    gmap = plane[None, :, None, None].expand(1, 4, h // 16, w // 16).contiguous()
    depth, ok = head.corner_ground_depth(center[None, None],
                                         full.reshape(1, 1, 2, 16), [meta], gmap)
    assert ok.all()
    assert torch.allclose(depth[0, 0], on_plane[..., 2].mean(-1), atol=1e-3)


def test_depth_from_corners_is_a_trained_third_candidate_of_both_heads():
    """depth_from_corners: the dense head and the decoder get a 4th depth channel
    (the corners' log-sigma), the corner candidate is fused and trained
    (enc.loss_depth_corners, loss_depth_corners); predictions report depth_corners;
    without the option the candidate is only reported at test time."""
    model = _keypoint_model(depth_from_corners=True)
    assert model.proposal_head.num_depth_outputs == 4
    assert model.bbox_head.num_depth_outputs == 4
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    losses = _train_losses(model, batch)
    for key in ('enc.loss_depth_corners', 'loss_depth_corners', 'd0.loss_depth_corners'):
        assert key in losses and torch.isfinite(losses[key]), key
    sum(v for k, v in losses.items() if 'loss' in k).backward()
    w = model.bbox_head.depth_branches[-1].layers[-1].weight.grad
    assert w is not None and w[3].abs().sum() > 0  # the corners' log-sigma learns
    model.eval()
    data = model.data_preprocessor(copy.deepcopy(batch), False)
    with torch.no_grad():
        res = model.predict(data['inputs'], data['data_samples'])
    assert all(hasattr(r.pred_instances_3d, 'depth_corners') for r in res)
    # the fused depth lies between the candidates
    r = res[0].pred_instances_3d
    # (fmin / fmax: a candidate whose ray misses the plane is NaN and not fused)
    lo = torch.fmin(torch.fmin(r.depth_direct, r.depth_ground), r.depth_corners)
    hi = torch.fmax(torch.fmax(r.depth_direct, r.depth_ground), r.depth_corners)
    z = r.bboxes_3d.gravity_center[:, 2]
    assert ((z >= lo - 1e-3) & (z <= hi + 1e-3)).all()
    plain = _keypoint_model(depth_from_corners=False)
    assert plain.proposal_head.num_depth_outputs == 3
    assert not any('corners' in k for k in _train_losses(plain, batch))
    plain.eval()
    with torch.no_grad():
        res = plain.predict(data['inputs'], data['data_samples'])
    assert hasattr(res[0].pred_instances_3d, 'depth_corners')
    with pytest.raises(ValueError, match='depth_from_corners'):
        bad = copy.deepcopy(Config.fromfile(SMALL).model)
        bad.bbox_head.depth_from_corners = True
        MODELS.build(bad)


def _predict_and_capture_head_inputs():
    """``(head, results, outs, metas, ground_map)`` of a keypoint model's prediction
    on fake frames: the inputs its ``predict_by_feat`` was called with (the head's
    method restored afterwards)."""
    model = _keypoint_model(depth_from_corners=False)
    head = model.bbox_head
    head.test_cfg.update(score_thr=0.0, max_per_img=10)  # an untrained model's scores
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    model.eval()
    data = model.data_preprocessor(copy.deepcopy(batch), False)
    seen = {}
    orig = head.predict_by_feat

    def spy(outs, metas, rescale=True, ground_map=None):
        seen.update(outs=outs, metas=metas, ground_map=ground_map)
        return orig(outs, metas, rescale=rescale, ground_map=ground_map)

    head.predict_by_feat = spy
    try:
        with torch.no_grad():
            res = model.predict(data['inputs'], data['data_samples'])
    finally:
        del head.predict_by_feat  # the class's method again
    return head, res, seen['outs'], seen['metas'], seen['ground_map']


def test_reported_corner_depth_is_computed_for_kept_predictions_only():
    """Without depth_from_corners the corners' candidate is not computed for every
    query and dense cell (the test-time hot path): predict_by_feat computes it for
    the kept predictions, equal to corner_ground_depth of their centres and
    keypoints, and NaN where a bottom corner's ray misses the plane."""
    head, res, outs, metas, gmap = _predict_and_capture_head_inputs()
    assert 'depth_corners' not in outs and 'kpt' in outs and gmap is not None
    with torch.no_grad():
        full, ok = head.corner_ground_depth(outs['center'][None], outs['kpt'][None],
                                            metas, gmap)
    full = full[0].masked_fill(~ok[0], float('nan'))
    for b, r in enumerate(res):
        p = r.pred_instances_3d
        assert len(p.query_index) > 0
        torch.testing.assert_close(p.depth_corners, full[b, p.query_index],
                                   equal_nan=True)
    # a query whose bottom corners point at the image's top row (above the horizon
    # of the fake cameras): its rays miss the ground, its candidate is NaN, not 0
    outs = {k: v.clone() for k, v in outs.items()}
    q0 = int(res[0].pred_instances_3d.query_index[0])
    kpt = outs['kpt'][0, q0].reshape(8, 2)
    kpt[:, 1] = -outs['center'][0, q0, 1]
    outs['kpt'][0, q0] = kpt.reshape(-1)
    r3, _ = head.predict_by_feat(outs, metas, ground_map=gmap)
    k = (r3[0].query_index == q0).nonzero()[0, 0]
    assert torch.isnan(r3[0].depth_corners[k])
    assert torch.isfinite(r3[0].depth_direct).all()


def test_depth_output_places_the_boxes_at_the_chosen_candidate():
    """test_cfg.depth_output='corners' / 'ground': each output box's gravity centre
    takes that candidate's depth where it is finite (the fused depth where the
    candidate's rays miss the plane), moved along the ray of its projected centre;
    the boxes, scores, sizes and observation angles are otherwise the fused output's.
    An unknown value, or a candidate the head does not have, is refused."""
    head, _, outs, metas, gmap = _predict_and_capture_head_inputs()
    orig = head.predict_by_feat
    # one query whose bottom corners point above the horizon: no corners candidate
    outs = {k: v.clone() for k, v in outs.items()}
    fused, _ = orig(outs, metas, ground_map=gmap)
    q0 = int(fused[0].query_index[0])
    kpt = outs['kpt'][0, q0].reshape(8, 2)
    kpt[:, 1] = -outs['center'][0, q0, 1]
    outs['kpt'][0, q0] = kpt.reshape(-1)
    fused, _ = orig(outs, metas, ground_map=gmap)
    for name in ('corners', 'ground'):
        head.test_cfg['depth_output'] = name
        moved, _ = orig(outs, metas, ground_map=gmap)
        for f, m, meta in zip(fused, moved, metas):
            assert torch.equal(f.query_index, m.query_index)
            assert torch.equal(f.scores_3d, m.scores_3d)
            cand = getattr(f, f'depth_{name}')
            ok = torch.isfinite(cand) & (cand > 0)
            z = m.bboxes_3d.gravity_center[:, 2]
            torch.testing.assert_close(z[ok], cand[ok])
            torch.testing.assert_close(z[~ok], f.bboxes_3d.gravity_center[~ok, 2])
            cam = torch.as_tensor(meta['cam2img'], dtype=torch.float32)[:3, :3]

            def uv(boxes):
                p = boxes.gravity_center @ cam.T
                return p[:, :2] / p[:, 2:]

            torch.testing.assert_close(uv(m.bboxes_3d), uv(f.bboxes_3d), atol=1e-3,
                                       rtol=0)
            torch.testing.assert_close(m.bboxes_3d.dims, f.bboxes_3d.dims)
            alpha = lambda b: b.yaw - torch.atan2(b.gravity_center[:, 0],  # noqa: E731
                                                  b.gravity_center[:, 2])
            torch.testing.assert_close(wrap_angle(alpha(m.bboxes_3d) - alpha(f.bboxes_3d)),
                                       torch.zeros_like(m.scores_3d), atol=1e-3, rtol=0)
        if name == 'corners':
            k = (moved[0].query_index == q0).nonzero()[0, 0]
            assert not torch.isfinite(fused[0].depth_corners[k])
            assert (fused[0].depth_corners != fused[0].bboxes_3d.gravity_center[:, 2]).any()
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.test_cfg = dict(depth_output='median')  # the detector passes it to the head
    with pytest.raises(ValueError, match='depth_output'):
        MODELS.build(cfg)
    cfg.test_cfg = dict(depth_output='corners')
    cfg.bbox_head.update(depth_from_ground='pred', with_keypoints=False)
    with pytest.raises(ValueError, match='with_keypoints'):
        MODELS.build(cfg)


def test_center_weights_by_depth_weigh_far_objects_by_their_metric_cost():
    """(z / z0) ** p per axis, z0 ** p the mean of z ** p: mean 1 per axis (the loss
    keeps its scale), v (p = 2) grows with the square of the depth, clipped."""
    from monogae.models.head import center_weights_by_depth
    z = torch.tensor([20.0, 40.0, 60.0])
    w = center_weights_by_depth(z, (1, 2))
    assert w.shape == (3, 2)
    torch.testing.assert_close(w.mean(0), torch.ones(2))
    torch.testing.assert_close(w[:, 0], z / z.mean())
    torch.testing.assert_close(w[2, 1] / w[0, 1], torch.tensor(9.0))
    torch.testing.assert_close(center_weights_by_depth(z, (0, 0)), torch.ones(3, 2))
    w = center_weights_by_depth(torch.tensor([1.0, 100.0, 100.0]), (1, 2))
    assert float(w.min()) == pytest.approx(0.2) and float(w.max()) <= 5.0
    assert center_weights_by_depth(torch.zeros(0), (1, 2)).shape == (0, 2)


def test_center_depth_weighting_changes_only_the_centre_losses_of_both_heads():
    """center_depth_weighting: exponents (0, 0) give the unweighted losses exactly;
    (1, 2) change the projected centre's losses (decoder layers and dense head) and
    nothing else; a bad value is refused."""
    batch = make_fake_batch(2, HW, num_objects=(3, 2), seed=5)
    base = _train_losses(_keypoint_model(), batch)
    same = _train_losses(_keypoint_model(center_depth_weighting=(0, 0)), batch)
    weighted = _train_losses(_keypoint_model(center_depth_weighting=(1, 2)), batch)
    for k, v in base.items():
        torch.testing.assert_close(same[k], v)
        if k.endswith('loss_center'):
            assert not torch.allclose(weighted[k], v), k
        else:
            torch.testing.assert_close(weighted[k], v)
    assert {'loss_center', 'd0.loss_center', 'enc.loss_center'} <= set(base)
    with pytest.raises(ValueError, match='center_depth_weighting'):
        _keypoint_model(center_depth_weighting=(1.0,))


def _fine_level_model(**kw):
    cfg = copy.deepcopy(Config.fromfile(osp.join(ROOT, 'configs',
                                                 'monogae_r18_synthetic.py')).model)
    cfg.num_queries = 20
    cfg.decoder_fine_level = True
    cfg.update(kw)
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.init_weights()
    return model


def test_decoder_fine_level_samples_the_stride_4_map():
    """decoder_fine_level: the decoder's cross-attention gets the dense head's stride-4
    map as a fifth value level; a change of that map alone moves the decoder's output,
    it trains, and padded batches get its mask and valid ratios."""
    model = _fine_level_model()
    levels = model.num_feature_levels
    assert all(layer.cross_attn.num_levels == levels + 1 for layer in model.decoder.layers)
    model.train()
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    losses = model.loss(data['inputs'], data['data_samples'])
    total = sum(v for k, v in losses.items() if 'loss' in k)
    total.backward()
    assert torch.isfinite(total)
    # it trains
    grad = model.decoder.layers[0].cross_attn.value_proj.weight.grad
    assert grad is not None and grad.abs().sum() > 0

    # the appended level: shapes, start index, valid ratios, its tokens = the map's
    enc_shapes = torch.tensor([[8, 16], [4, 8], [2, 4], [1, 2]])
    dec = dict(memory=torch.zeros(2, int(enc_shapes.prod(1).sum()), 4),
               spatial_shapes=enc_shapes,
               level_start_index=torch.tensor([0, 128, 160, 168]),
               valid_ratios=torch.ones(2, 4, 2), memory_mask=None)
    feat = torch.randn(2, 16 * 32, 4)
    out = model.append_value_level(dec, feat, (16, 32))
    assert out['spatial_shapes'].tolist()[-1] == [16, 32]
    assert out['level_start_index'].tolist() == [0, 128, 160, 168, 170]
    assert torch.equal(out['memory'][:, 170:], feat) and out['valid_ratios'].shape == (2, 5, 2)
    # padded batch: input mask (1 = padding) -> mask and valid ratio of the new level
    mask = torch.zeros(2, 64, 128)
    mask[1, :, 96:] = 1
    mask[1, 40:] = 1
    dec.update(input_mask=mask, memory_mask=torch.zeros(2, 170, dtype=torch.bool))
    out = model.append_value_level(dec, feat, (16, 32))
    m = out['memory_mask'][:, 170:].view(2, 16, 32)
    assert not m[0].any() and m[1, :, 24:].all() and m[1, 10:].all() and not m[1, :10, :24].any()
    assert torch.allclose(out['valid_ratios'][1, -1], torch.tensor([0.75, 0.625]))

    # test time: the fine map reaches the decoder's output
    model.eval()
    data = model.data_preprocessor(copy.deepcopy(batch), False)
    seen = {}

    def grab(module, args, kwargs, output):
        seen['value_len'] = kwargs['value'].shape[1]
    hook = model.decoder.layers[-1].cross_attn.register_forward_hook(grab, with_kwargs=True)
    with torch.no_grad():
        head_in, _ = model._run(data['inputs'], data['data_samples'])
    hook.remove()
    dense = head_in['dense_outs']
    n_fine = dense['grid'][0] * dense['grid'][1]
    assert dense['grid'] == (HW[0] // 4, HW[1] // 4)
    assert seen['value_len'] == sum(h * w for h, w in
                                    [(8, 16), (4, 8), (2, 4), (1, 2)]) + n_fine
    with pytest.raises(ValueError, match='fine_feature_index'):
        _fine_level_model(fine_feature_index=None,
                          proposal_head=dict(type='DenseProposalHead', level=0))



def test_decoder_fine_level_changes_the_decoder_output_only():
    """With the option the decoder's output depends on the tokens of the appended level
    (the same queries and references: only those tokens are changed); without it the
    level is not appended."""
    batch = make_fake_batch(1, HW, num_objects=(2, ), seed=4)
    for fine_level in (True, False):
        model = _fine_level_model(decoder_fine_level=fine_level)
        model.eval()
        with torch.no_grad():  # spread the attention over the levels and points
            for layer in model.decoder.layers:
                layer.cross_attn.attention_weights.weight.normal_(std=0.5)
        data = model.data_preprocessor(copy.deepcopy(batch), False)
        calls = []
        orig = model.append_value_level

        def scaled(dec_in, feat, grid, orig=orig, calls=calls):
            calls.append(grid)
            return orig(dec_in, feat * 3.0 + 1.0, grid)
        with torch.no_grad():
            a, _ = model._run(data['inputs'], data['data_samples'])
            model.append_value_level = scaled
            b, _ = model._run(data['inputs'], data['data_samples'])
        assert torch.equal(a['dense_outs']['cls'], b['dense_outs']['cls'])
        if fine_level:
            assert calls == [(HW[0] // 4, HW[1] // 4)]
            assert not torch.allclose(a['hidden_states'], b['hidden_states'])
        else:
            assert calls == []
            assert torch.equal(a['hidden_states'], b['hidden_states'])


@pytest.mark.parametrize('scale', [0.0, 0.25, 1.0])
def test_center_depth_grad_passes_a_share_of_the_ground_depth_gradient(scale):
    """center_depth_grad = s: the ground-plane depth candidate's gradient reaches the
    projected centre s times (0: detached, the default), the forward pass unchanged;
    the height (size residual) stays detached."""
    head = _model(depth='denorm').bbox_head
    head.center_depth_grad = scale
    cam = [[500., 0, 240, 0], [0, 500., 144, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    metas = [dict(img_shape=(288, 480), cam2img=cam, denorm=[0.0, -1.0, 0.0, 6.0])]
    torch.manual_seed(0)

    def run(grad_scale):
        head.center_depth_grad = grad_scale
        # (layers, batch, queries, ...)
        center = torch.tensor([[[[0.4, 0.6], [0.55, 0.7]]]], requires_grad=True)
        dim_res = torch.zeros(1, 1, 2, 3, requires_grad=True)
        res = dict(cls=torch.zeros(1, 1, 2, 3), center=center, dim_res=dim_res,
                   depth_logit=torch.zeros(1, 1, 2), depth_log_var=torch.zeros(1, 1, 2),
                   ground_log_var=torch.zeros(1, 1, 2))
        out = head._finalize_depth(res, None, metas)
        if out['depth_ground'].requires_grad:  # not with the centre detached
            out['depth_ground'].sum().backward()
        return out['depth_ground'].detach(), center.grad, dim_res.grad

    d1, g1, _ = run(1.0)
    assert g1 is not None and g1[..., 1].abs().min() > 0  # depth depends on v
    d, g, gdim = run(scale)
    assert torch.equal(d, d1)
    if scale == 0:
        assert g is None or not g.any()
    else:
        assert torch.allclose(g, scale * g1)
    assert gdim is None or not gdim.any()
    with pytest.raises(ValueError, match='center_depth_grad'):
        _model(depth='denorm', seed=0).bbox_head.__class__(center_depth_grad=-1.0)


@pytest.mark.parametrize('scale', [0.0, 0.5])
def test_iou_center_grad_passes_a_share_of_the_iou_gradient_to_the_centre(scale):
    """iou_center_grad = s: the 2D IoU loss (its box is centre -/+ lrtb) reaches the
    projected centre s times (1: all, the default), the extents fully, the loss value
    unchanged."""
    head = _model().bbox_head
    batch = make_fake_batch(2, HW, num_objects=(3, 2), seed=5)
    gts = head._collect_gt(batch['data_samples'])
    metas = [ds.metainfo for ds in batch['data_samples']]
    b_idx = torch.tensor([0, 0, 1])
    q_idx = torch.tensor([0, 2, 1])
    g_idx = torch.tensor([0, 2, 1])

    def run(s):
        head.iou_center_grad = s
        torch.manual_seed(0)
        out = dict(cls=torch.zeros(2, 3, 3), center=torch.rand(2, 3, 2),
                   lrtb=torch.rand(2, 3, 4) * 0.2 + 0.05, depth=torch.rand(2, 3) * 40 + 5,
                   depth_log_var=torch.zeros(2, 3), dim_res=torch.zeros(2, 3, 3),
                   angle_cls=torch.zeros(2, 3, head.num_angle_bins),
                   angle_res=torch.zeros(2, 3, head.num_angle_bins))
        if head.with_keypoints:
            out['kpt'] = torch.zeros(2, 3, 16)
        for k in ('center', 'lrtb'):
            out[k].requires_grad_(True)
        loss = head.loss_matched(out, b_idx, q_idx, g_idx, gts, metas)['loss_iou']
        loss.backward()
        gc = out['center'].grad  # None: detached from the loss
        gc = torch.zeros_like(out['center']) if gc is None else gc.clone()
        return loss.detach(), gc, out['lrtb'].grad.clone()

    l1, gc1, gl1 = run(1.0)
    assert gc1[b_idx, q_idx].abs().sum() > 0
    ls, gcs, gls = run(scale)
    assert torch.equal(ls, l1)
    assert torch.allclose(gcs, scale * gc1)
    assert torch.equal(gls, gl1)
    with pytest.raises(ValueError, match='iou_center_grad'):
        head.__class__(iou_center_grad=float('nan'))

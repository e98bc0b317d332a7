"""The MonoGAE detector end to end on fake data: losses, gradients reaching every
trainable parameter, predictions (format, flip handling), padded batches, a backbone
swap by config, the ablation configs, and a tiny training loop whose loss decreases."""
import copy
import math
import os.path as osp
import shutil

import pytest
import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import CameraInstance3DBoxes
from mmengine import Config
from mmengine.optim import OptimWrapper

import monogae.models  # noqa: F401
from monogae.models.testing import make_fake_batch

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
CFG_DIR = osp.join(ROOT, 'configs')
SMALL = osp.join(CFG_DIR, '_base_', 'models', 'monogae_r18_small.py')
HW = (64, 128)


pytestmark = pytest.mark.usefixtures('one_thread')


def small_model_cfg(**overrides):
    cfg = Config.fromfile(SMALL)
    model = copy.deepcopy(cfg.model)
    model.num_queries = 20
    for key, value in overrides.items():
        model[key] = value
    return model


def build(cfg, seed=0):
    torch.manual_seed(seed)
    model = MODELS.build(cfg)
    return model


def _losses(model, batch, training=True):
    data = model.data_preprocessor(batch, training)
    return model.loss(data['inputs'], data['data_samples'])


def test_loss_keys_and_gradients_reach_every_trainable_parameter():
    model = build(small_model_cfg())
    model.train()
    # several parameters start at exactly zero (sampling offsets, zero-init residual
    # BN, refinement outputs), which blocks gradients at step 0 only: perturb them
    with torch.no_grad():
        for p in model.parameters():  # noqa: B007
            p.add_(torch.randn_like(p) * 1e-2)
    batch = make_fake_batch(2, HW, num_objects=(3, 1), seed=3)
    losses = _losses(model, batch)
    names = {'loss_cls', 'loss_bbox', 'loss_center', 'loss_iou', 'loss_dim', 'loss_angle',
             'loss_depth'}
    assert names <= set(losses) and 'loss_ground' in losses
    assert {f'd0.{n}' for n in names} <= set(losses)  # auxiliary decoder layer
    assert not any(k.startswith('d1.') for k in losses)  # 2 layers: d0 + last
    total = sum(losses.values())
    assert torch.isfinite(total)
    total.backward()
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    missing = [n for n, p in trainable if p.grad is None or float(p.grad.abs().sum()) == 0.0]
    assert not missing, missing
    assert len(trainable) > 100


def test_predict_outputs_flip_and_visualisation_hooks():
    model = build(small_model_cfg(test_cfg=dict(max_per_img=7, score_thr=0.0)))
    model.eval()
    batch = make_fake_batch(2, HW, num_objects=(2, 0), seed=4, flip=[False, False])
    with torch.no_grad():
        data = model.data_preprocessor(copy.deepcopy(batch), False)
        out = model.predict(data['inputs'], data['data_samples'])
    assert len(out) == 2
    p3, p2 = out[0].pred_instances_3d, out[0].pred_instances
    assert isinstance(p3.bboxes_3d, CameraInstance3DBoxes) and len(p3.bboxes_3d) == 7
    assert p3.scores_3d.shape == (7, ) and p3.labels_3d.dtype == torch.long
    assert (p3.scores_3d[:-1] >= p3.scores_3d[1:]).all()
    assert p2.bboxes.shape == (7, 4) and (p2.bboxes[:, 2] >= p2.bboxes[:, 0]).all()
    assert (p3.bboxes_3d.tensor[:, 2] > 0).all()
    assert out[0].pred_ground_map.shape == (4, 4, 8)
    w = model.get_ground_attn_weights()
    assert len(w) == 2 and w[-1].shape == (2, 4, 20, 4 * 8)
    assert model.ground_shape == (4, 8)
    assert torch.allclose(w[-1].sum(-1), torch.ones(2, 4, 20), atol=1e-5)

    # same image tagged as flipped (cx = W/2, so cam2img is unchanged): boxes mirrored
    flipped = copy.deepcopy(batch)
    for ds in flipped['data_samples']:
        ds.set_metainfo(dict(flip=True))
    with torch.no_grad():
        data = model.data_preprocessor(flipped, False)
        out_f = model.predict(data['inputs'], data['data_samples'])
    a = p3.bboxes_3d.tensor
    b = out_f[0].pred_instances_3d.bboxes_3d.tensor
    assert torch.allclose(b[:, 0], -a[:, 0], atol=1e-5)
    assert torch.allclose(b[:, 1:6], a[:, 1:6], atol=1e-5)
    d = torch.remainder(b[:, 6] - (math.pi - a[:, 6]) + math.pi, 2 * math.pi) - math.pi
    assert d.abs().max() < 1e-5
    bb = out_f[0].pred_instances.bboxes
    w_img = HW[1]
    assert torch.allclose(bb[:, 0], (w_img - p2.bboxes[:, 2]).clamp(0, w_img), atol=1e-4)


def test_optimize_for_inference_keeps_outputs_and_refuses_training():
    model = build(small_model_cfg(test_cfg=dict(max_per_img=7, score_thr=0.0)))
    model.eval()
    # non-trivial BN statistics, so that folding them into the convolutions matters
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    batch = make_fake_batch(2, HW, num_objects=(2, 1), seed=6)
    fast = copy.deepcopy(model).optimize_for_inference()
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in fast.backbone.modules())
    assert n_bn == 0  # every backbone BN folded
    assert fast.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        ref = model(**model.data_preprocessor(copy.deepcopy(batch), False), mode='tensor')
        out = fast(**fast.data_preprocessor(copy.deepcopy(batch), False), mode='tensor')
        p_ref = model(**model.data_preprocessor(copy.deepcopy(batch), False), mode='predict')
        p_out = fast(**fast.data_preprocessor(copy.deepcopy(batch), False), mode='predict')
    for key in ('cls', 'depth', 'ground_map'):
        a, b = ref[key], out[key]
        assert a.shape == b.shape
        assert (a - b).abs().max() < 1e-4 * max(1.0, float(a.abs().max())), key
    a = p_ref[0].pred_instances_3d.bboxes_3d.tensor
    b = p_out[0].pred_instances_3d.bboxes_3d.tensor
    assert a.shape == b.shape and torch.allclose(a, b, atol=1e-3, rtol=1e-4)
    with pytest.raises(RuntimeError, match='cannot be trained'):
        _losses(fast, batch)


def test_padded_batch_uses_masks():
    model = build(small_model_cfg())
    model.eval()
    big = make_fake_batch(1, (64, 128), num_objects=(2, ), seed=5)
    small = make_fake_batch(1, (40, 96), num_objects=(1, ), seed=6)
    batch = dict(inputs=dict(img=big['inputs']['img'] + small['inputs']['img']),
                 data_samples=big['data_samples'] + small['data_samples'])
    data = model.data_preprocessor(batch, False)
    assert data['inputs']['imgs'].shape[-2:] == (64, 128)
    feats = model.extract_feat(data['inputs'])
    enc, dec, ground = model.pre_transformer(feats, data['data_samples'])
    assert enc['feat_mask'] is not None and ground['mask'].shape == (2, 4, 8)
    assert bool(ground['mask'][0].any()) is False and bool(ground['mask'][1].any())
    assert torch.allclose(enc['valid_ratios'][1, 0], torch.tensor([0.75, 0.625]))
    assert (enc['valid_ratios'][0] == 1).all()
    with torch.no_grad():
        out = model.predict(data['inputs'], data['data_samples'])
    assert all(torch.isfinite(o.pred_instances_3d.bboxes_3d.tensor).all() for o in out)


@pytest.mark.parametrize('backbone,in_channels', [
    (dict(type='mmdet.ResNetV1d', depth=18, out_indices=(1, 2, 3), init_cfg=None),
     [128, 256, 512]),
    (dict(type='mmdet.RegNet', arch='regnetx_400mf', out_indices=(1, 2, 3), init_cfg=None),
     [64, 160, 384]),
])
def test_backbone_swap_by_config(backbone, in_channels):
    cfg = small_model_cfg()
    cfg.backbone = backbone
    cfg.neck.in_channels = in_channels
    model = build(cfg)
    assert type(model.backbone).__name__ == backbone['type'].split('.')[-1]
    losses = _losses(model, make_fake_batch(1, HW, num_objects=(2, ), seed=7))
    total = sum(losses.values())
    assert torch.isfinite(total)
    total.backward()


def test_no_ground_model_and_errors():
    cfg = small_model_cfg(ground_module=None)
    with pytest.raises(ValueError, match='ground'):
        build(cfg)
    cfg.decoder.layer_cfg.with_ground_attn = False
    model = build(cfg)
    losses = _losses(model, make_fake_batch(1, HW, num_objects=(2, ), seed=8))
    assert 'loss_ground' not in losses and 'loss_cls' in losses
    assert model.get_ground_attn_weights() is None
    with pytest.raises(ValueError, match='imgs'):
        model.extract_feat(dict(imgs=torch.zeros(3, 64, 64)))


def _ablation_dir(tmp_path):
    """The real configs; when the dataset bases are not there (yet), a copy with stub
    dataset bases holding a pipeline with GenerateGroundPlaneMap."""
    if osp.exists(osp.join(CFG_DIR, '_base_', 'datasets', 'dair_v2x_i_mono3d.py')):
        return CFG_DIR
    dst = tmp_path / 'configs'
    shutil.copytree(CFG_DIR, dst)
    (dst / '_base_' / 'datasets').mkdir(exist_ok=True)
    (dst / '_base_' / 'datasets' / 'dair_v2x_i_mono3d.py').write_text(
        "train_pipeline = [dict(type='LoadImageFromFileMono3D'),\n"
        "                  dict(type='GenerateGroundPlaneMap', mode='refined', stride=16)]\n"
        "train_dataloader = dict(batch_size=2, dataset=dict(pipeline=train_pipeline))\n")
    return str(dst)


ABLATIONS = {
    'monogae_r50_ground_depth.py': lambda m: m.ground_module.out_channels == 1,
    'monogae_r50_ground_equation.py': lambda m: m.ground_module.ground_repr == 'equation',
    'monogae_r50_no_ground_predictor.py': lambda m: not hasattr(m.ground_module, 'predictor'),
    'monogae_r50_no_ground_conv.py': lambda m: not m.ground_module.with_conv,
    'monogae_r50_no_ground_encoder.py': lambda m: not hasattr(m.ground_module, 'encoder'),
    'monogae_r50_no_ground.py': lambda m: m.ground_module is None,
    'monogae_r50_venc2.py': lambda m: len(m.encoder.layers) == 2,
    'monogae_r50_venc4.py': lambda m: len(m.encoder.layers) == 4,
    'monogae_r50_genc2.py': lambda m: len(m.ground_module.encoder.layers) == 2,
    'monogae_r50_genc3.py': lambda m: len(m.ground_module.encoder.layers) == 3,
    'monogae_r50_dec2.py': lambda m: m.decoder.num_layers == 2 and m.bbox_head.num_pred_layer == 2,
    'monogae_r50_dec4.py': lambda m: m.decoder.num_layers == 4 and m.bbox_head.num_pred_layer == 4,
}


@pytest.mark.parametrize('name', sorted(ABLATIONS))
def test_ablation_configs_build_and_run(name, tmp_path):
    cfg = Config.fromfile(osp.join(_ablation_dir(tmp_path), 'ablations', name))
    model_cfg = cfg.model
    if name.startswith('monogae_r50_ground_'):
        mode = name[len('monogae_r50_ground_'):-3]
        gens = [t for t in cfg.train_pipeline if t['type'] == 'GenerateGroundPlaneMap']
        assert gens and all(t['mode'] == mode for t in gens)
        loader_gens = [t for t in cfg.train_dataloader.dataset.pipeline
                       if t['type'] == 'GenerateGroundPlaneMap']
        assert loader_gens and loader_gens[0]['mode'] == mode
    # keep the paper transformer (256 channels) but a small backbone and few queries
    model_cfg.backbone = dict(type='mmdet.ResNet', depth=18, out_indices=(1, 2, 3),
                              init_cfg=None)
    model_cfg.neck.in_channels = [128, 256, 512]
    model_cfg.num_queries = 10
    model = build(model_cfg)
    assert ABLATIONS[name](model)
    repr_ = model.ground_module.ground_repr if model.ground_module is not None else 'refined'
    losses = _losses(model, make_fake_batch(1, HW, num_objects=(2, ), seed=9,
                                            ground_repr=repr_))
    assert ('loss_ground' in losses) == (model.ground_module is not None and
                                         model.ground_module.with_ground_predictor)
    assert torch.isfinite(sum(losses.values()))


def test_paper_model_config_values():
    cfg = Config.fromfile(osp.join(CFG_DIR, '_base_', 'models', 'monogae_r50.py'))
    m = cfg.model
    assert m.backbone.depth == 50 and m.backbone.init_cfg.checkpoint == 'torchvision://resnet50'
    assert m.num_queries == 100 and m.encoder.num_layers == 3 and m.decoder.num_layers == 3
    assert m.ground_module.encoder.num_layers == 1 and m.neck.num_outs == 4
    weights = [m.bbox_head[k].loss_weight for k in
               ('loss_cls', 'loss_bbox', 'loss_center', 'loss_iou', 'loss_dim', 'loss_angle',
                'loss_depth')] + [m.ground_module.loss_ground.loss_weight]
    assert weights == [2, 10, 5, 2, 1, 1, 1, 1]
    sched = Config.fromfile(osp.join(CFG_DIR, '_base_', 'schedules', 'monogae_adamw_200e.py'))
    assert sched.optim_wrapper.optimizer.lr == 2e-4
    assert sched.optim_wrapper.optimizer.weight_decay == 1e-5
    assert sched.param_scheduler[0].milestones == [125, 160] and sched.max_epochs == 200
    # the full model builds (no weights are loaded without init_weights)
    m.backbone.init_cfg = None
    model = build(m)
    assert model.bbox_head.num_pred_layer == 3 and model.num_queries == 100
    n_params = sum(p.numel() for p in model.parameters())
    assert 30e6 < n_params < 60e6, n_params


def test_tiny_training_loop_loss_decreases():
    model = build(small_model_cfg(), seed=1)
    model.init_weights()
    model.train()
    optim = OptimWrapper(torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-5))
    batch = make_fake_batch(2, HW, num_objects=(3, 2), seed=10)
    history = []
    for _ in range(10):
        log_vars = model.train_step(copy.deepcopy(batch), optim)
        history.append(float(log_vars['loss'].detach()))
    assert all(math.isfinite(v) for v in history)
    assert sum(history[-3:]) / 3 < 0.7 * history[0], history


class _FakeFrames(torch.utils.data.Dataset):
    """In-memory frames in the packed format (``inputs.img`` + ``data_samples``)."""

    def __init__(self, n=4):
        batch = make_fake_batch(n, HW, num_objects=(3, 2, 0, 4), seed=11)
        self.items = [dict(inputs=dict(img=img), data_samples=ds)
                      for img, ds in zip(batch['inputs']['img'], batch['data_samples'])]
        self.metainfo = dict(classes=('Car', 'Pedestrian', 'Cyclist'))

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return copy.deepcopy(self.items[i])


def test_runner_training_smoke_with_the_schedule_and_runtime_configs(tmp_path):
    from mmengine.runner import Runner
    sched = Config.fromfile(osp.join(CFG_DIR, '_base_', 'schedules', 'monogae_adamw_200e.py'))
    runtime = Config.fromfile(osp.join(CFG_DIR, '_base_', 'default_runtime.py'))
    assert runtime.custom_imports.imports == ['monogae']
    hooks = copy.deepcopy(runtime.default_hooks)
    hooks.logger.interval = 1
    hooks.checkpoint.interval = 1
    hooks.pop('visualization')
    runner = Runner(
        model=small_model_cfg(), work_dir=str(tmp_path),
        train_dataloader=dict(dataset=_FakeFrames(4), batch_size=2, num_workers=0,
                              sampler=dict(type='DefaultSampler', shuffle=False),
                              collate_fn=dict(type='pseudo_collate')),
        optim_wrapper=sched.optim_wrapper, param_scheduler=sched.param_scheduler,
        train_cfg=dict(type='EpochBasedTrainLoop', max_epochs=1, val_interval=10),
        default_hooks=hooks, default_scope='mmdet3d', env_cfg=runtime.env_cfg,
        log_processor=runtime.log_processor, log_level='WARNING')
    model = runner.train()
    assert runner.iter == 2 and osp.exists(osp.join(str(tmp_path), 'epoch_1.pth'))
    ckpt = torch.load(osp.join(str(tmp_path), 'epoch_1.pth'), map_location='cpu',
                      weights_only=False)
    assert any(k.startswith('ground_module.') for k in ckpt['state_dict'])
    assert model.training


@pytest.mark.slow
def test_overfit_fake_frames_3d_boxes():
    """250 iterations on 4 fake frames: most objects recovered at 3D IoU > 0.5.
    (At 150 it passed with two threads but not with one, 7 of 14: the thread count
    changes the float summation order and so the run; 250 passes with both.)"""
    cfg = small_model_cfg()
    cfg.num_queries = 30
    model = build(cfg, seed=0)
    model.init_weights()
    batch = make_fake_batch(4, (96, 192), num_objects=(4, 3, 5, 2), seed=3,
                            depth_range=(8, 30))
    optim = OptimWrapper(torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-5),
                         clip_grad=dict(max_norm=1.0))
    model.train()
    for _ in range(250):
        model.train_step(copy.deepcopy(batch), optim)
    model.eval()
    with torch.no_grad():
        data = model.data_preprocessor(copy.deepcopy(batch), False)
        out = model.predict(data['inputs'], data['data_samples'])
    best = []
    for o, ds in zip(out, batch['data_samples']):
        keep = o.pred_instances_3d.scores_3d > 0.3
        gt = ds.gt_instances_3d.bboxes_3d
        if not keep.any():
            best += [0.0] * len(gt)
            continue
        iou = CameraInstance3DBoxes.overlaps(gt, o.pred_instances_3d.bboxes_3d[keep])
        best += iou.max(1).values.tolist()
    assert sum(v > 0.5 for v in best) / len(best) >= 0.6, best

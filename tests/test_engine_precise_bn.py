"""PreciseBNHook / update_bn_stats: BatchNorm statistics recomputed over training batches."""
import copy
import logging
import os.path as osp

import pytest
import torch
from mmdet3d.registry import HOOKS, MODELS
from mmengine import Config

import monogae  # noqa: F401  (registers the hook and the models)
from monogae.engine import PreciseBNHook, update_bn_stats
from monogae.models.testing import make_fake_batch

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
SMALL = osp.join(ROOT, 'configs', '_base_', 'models', 'monogae_r18_small.py')

pytestmark = pytest.mark.usefixtures('one_thread')


class _Net(torch.nn.Module):
    """A BatchNorm layer, a dropout that records its mode, and an unused BatchNorm."""

    def __init__(self):
        super().__init__()
        self.bn = torch.nn.BatchNorm2d(3)
        self.unused = torch.nn.BatchNorm1d(4)  # a training-only branch
        self.drop = torch.nn.Dropout(0.5)
        self.drop_modes = []

    def test_step(self, x):
        self.drop_modes.append(self.drop.training)
        return self.drop(self.bn(x))


def _batches(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(2, 3, 5, 7, generator=g) * (1 + i) + i for i in range(n)]


def test_statistics_are_the_average_over_the_batches():
    net = _Net()
    net.bn.running_mean.fill_(7.0)
    net.unused.running_mean.fill_(3.0)
    net.train()
    batches = _batches(4)
    assert update_bn_stats(net, batches, num_batches=3) == 3
    used = batches[:3]
    want_mean = torch.stack([b.mean(dim=(0, 2, 3)) for b in used]).mean(0)
    want_var = torch.stack([b.var(dim=(0, 2, 3), unbiased=True) for b in used]).mean(0)
    torch.testing.assert_close(net.bn.running_mean, want_mean)
    torch.testing.assert_close(net.bn.running_var, want_var)
    assert int(net.bn.num_batches_tracked) == 3
    # the other modules ran in eval mode; modes and momentum are restored
    assert net.drop_modes == [False] * 3
    assert net.training and net.bn.training and net.bn.momentum == 0.1
    # a layer the forward does not reach keeps its statistics
    assert torch.all(net.unused.running_mean == 3.0)


@pytest.mark.parametrize('bad', ['empty', 'nan'])
def test_no_usable_batch_keeps_the_statistics(bad):
    net = _Net().eval()
    net.bn.running_mean.fill_(2.0)
    net.bn.running_var.fill_(5.0)
    batches = [] if bad == 'empty' else [torch.full((2, 3, 5, 7), float('nan'))]
    assert update_bn_stats(net, batches, num_batches=4) == 0
    assert torch.all(net.bn.running_mean == 2.0) and torch.all(net.bn.running_var == 5.0)
    assert not net.training and net.bn.momentum == 0.1


def test_a_failing_batch_leaves_the_model_as_it_was():
    net = _Net().train()
    net.bn.running_mean.fill_(2.0)
    bad = torch.zeros(2, 5, 5, 7)  # wrong channel count: the BatchNorm raises

    with pytest.raises(RuntimeError):
        update_bn_stats(net, _batches(1) + [bad], num_batches=4)
    assert torch.all(net.bn.running_mean == 2.0) and int(net.bn.num_batches_tracked) == 0
    assert net.training and net.bn.momentum == 0.1


class _Loop:
    def __init__(self, val_interval, val_begin=1):
        self.val_interval, self.val_begin = val_interval, val_begin


class _Loader(list):
    batch_size = 2


class _Runner:
    def __init__(self, model, loader, max_epochs, val_interval):
        self.model, self.train_dataloader = model, loader
        self.max_epochs, self.epoch = max_epochs, 0
        self.train_loop = _Loop(val_interval)
        self.logger = logging.getLogger('test_precise_bn')


@pytest.mark.parametrize('interval,want', [(None, [4, 8, 12]), (5, [5, 10, 12])])
def test_hook_runs_on_the_validated_epochs_and_the_last(interval, want):
    net = _Net()
    runner = _Runner(net, _Loader(_batches(3)), max_epochs=12, val_interval=4)
    hook = HOOKS.build(dict(type='PreciseBNHook', num_samples=5, interval=interval))
    ran = []
    for epoch in range(12):
        runner.epoch = epoch
        before = len(net.drop_modes)
        hook.after_train_epoch(runner)
        if len(net.drop_modes) > before:
            ran.append(epoch + 1)
            # 5 samples in batches of 2: 3 batches
            assert len(net.drop_modes) - before == 3
    assert ran == want


def test_hook_arguments_are_checked():
    with pytest.raises(ValueError, match='num_samples'):
        PreciseBNHook(num_samples=0)
    with pytest.raises(ValueError, match='interval'):
        PreciseBNHook(interval=0)


def test_the_detector_test_step_reaches_its_batchnorm_layers():
    """On the real model every BatchNorm layer of the test-time path is recomputed and
    the predictions change with the statistics only (the weights do not move)."""
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.num_queries = 20
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.train()
    weights = {k: v.clone() for k, v in model.state_dict().items()
               if 'running' not in k and 'num_batches' not in k}
    batches = [make_fake_batch(2, (64, 128), num_objects=(3, 1), seed=s) for s in range(2)]
    assert update_bn_stats(model, batches, num_batches=2) == 2
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert bns and all(int(m.num_batches_tracked) == 2 for m in bns)
    for k, v in model.state_dict().items():
        if k in weights:
            assert torch.equal(v, weights[k]), k
    assert model.training


class _ToyDataset(torch.utils.data.Dataset):
    def __init__(self):
        g = torch.Generator().manual_seed(1)
        self.items = [torch.randn(3, 4, 4, generator=g) * (1 + i) + i for i in range(6)]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return dict(inputs=self.items[i])


def _toy_model():
    from mmengine.model import BaseModel

    class Toy(BaseModel):
        def __init__(self):
            super().__init__()
            self.bn = torch.nn.BatchNorm2d(3)
            self.w = torch.nn.Parameter(torch.ones(1))

        def forward(self, inputs, data_samples=None, mode='tensor'):
            x = self.bn(torch.stack(inputs)) * self.w
            if mode == 'loss':
                return dict(loss=x.mean() * 0.0 + self.w.sum() * 0.0)
            return [x]
    return Toy()


def test_the_saved_checkpoint_holds_the_recomputed_statistics(tmp_path):
    """In a real mmengine run the hook runs before the checkpoint hook of the epoch: the
    last checkpoint's statistics are the average over the first training batches."""
    from mmengine.runner import Runner
    ds = _ToyDataset()
    runner = Runner(
        model=_toy_model(), work_dir=str(tmp_path), default_scope='mmdet3d',
        train_dataloader=dict(dataset=ds, batch_size=2, num_workers=0,
                              sampler=dict(type='DefaultSampler', shuffle=False),
                              collate_fn=dict(type='pseudo_collate')),
        optim_wrapper=dict(optimizer=dict(type='SGD', lr=0.0)),
        train_cfg=dict(by_epoch=True, max_epochs=2),
        default_hooks=dict(checkpoint=dict(type='CheckpointHook', interval=1),
                           logger=dict(type='LoggerHook', interval=1)),
        custom_hooks=[dict(type='PreciseBNHook', num_samples=4)])
    runner.train()
    ckpt = torch.load(tmp_path / 'epoch_2.pth', map_location='cpu', weights_only=False)
    got = ckpt['state_dict']['bn.running_mean']
    batches = [torch.stack(ds.items[0:2]), torch.stack(ds.items[2:4])]
    want = torch.stack([b.mean(dim=(0, 2, 3)) for b in batches]).mean(0)
    torch.testing.assert_close(got, want)
    assert int(ckpt['state_dict']['bn.num_batches_tracked']) == 2


def test_freeze_bn_hook_recomputes_then_keeps_the_statistics():
    """FreezeBNHook: before epoch begin_epoch the model trains as usual; at its start
    the statistics become the average over num_samples training frames, and from then
    on every BatchNorm layer stays in eval mode (re-applied before each iteration, as
    the loop puts the model back into training mode), so training no longer moves the
    statistics; the other modules keep their mode."""
    from monogae.engine import FreezeBNHook
    net = _Net()
    runner = _Runner(net, _Loader(_batches(4)), max_epochs=4, val_interval=2)
    hook = HOOKS.build(dict(type='FreezeBNHook', begin_epoch=2, num_samples=3))
    for epoch in range(4):
        runner.epoch = epoch
        hook.before_train_epoch(runner)
        net.train()  # what the training loop does after before_train_epoch
        hook.before_train_iter(runner, 0)
        if epoch < 2:
            assert net.bn.training and not net.drop_modes
            continue
        assert not net.bn.training and net.drop.training and net.training
        if epoch == 2:
            # 3 samples in batches of 2: the first 2 batches
            want = torch.stack([b.mean(dim=(0, 2, 3)) for b in _batches(2)]).mean(0)
            torch.testing.assert_close(net.bn.running_mean, want)
            frozen = net.bn.running_mean.clone()
        net.bn(_batches(1, seed=9)[0] * 5 + 3)  # a training forward
        assert torch.equal(net.bn.running_mean, frozen)
    assert len(net.drop_modes) == 2  # one recomputation only
    with pytest.raises(ValueError, match='begin_epoch'):
        FreezeBNHook(begin_epoch=-1)
    with pytest.raises(ValueError, match='num_samples'):
        FreezeBNHook(begin_epoch=1, num_samples=0)


def test_freeze_bn_hook_resumed_after_its_epoch_freezes_without_recomputing():
    net = _Net()
    net.bn.running_mean.fill_(4.0)
    runner = _Runner(net, _Loader(_batches(2)), max_epochs=4, val_interval=2)
    hook = HOOKS.build(dict(type='FreezeBNHook', begin_epoch=1, num_samples=2))
    runner.epoch = 3  # resumed in epoch 4
    hook.before_train_epoch(runner)
    net.train()
    hook.before_train_iter(runner, 0)
    assert not net.bn.training and torch.all(net.bn.running_mean == 4.0)
    assert not net.drop_modes

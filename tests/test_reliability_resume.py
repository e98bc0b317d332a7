"""Resume after a crash: exact mid-epoch resume, per-sample seeding, RNG state, the last
loadable checkpoint.

Fast tests use a toy model (dropout) and a toy dataset with random augmentation through
mmengine's runner and the plugin's ``ReliableEpochBasedTrainLoop``; the slow test kills
``tools/train.py`` on the small MonoGAE config with SIGKILL and resumes it.
"""
import json
import os
import os.path as osp
import pickle
import random
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch
import torch.nn as nn
from mmengine.evaluator import BaseMetric
from mmengine.hooks import Hook
from mmengine.model import BaseModel
from mmengine.runner import Runner
from torch.utils.data import DataLoader, Dataset

import monogae.engine  # noqa: F401  (registers the loop and hooks)
from monogae.engine import (EpochSampler, ReliableDataset, SeededIndex, check_checkpoint,
                            find_resumable_checkpoint, remove_stale_temp_files, sample_seed,
                            seeded_rng)
from monogae.engine.hooks import get_rng_state, set_rng_state

REPO = osp.abspath(osp.join(osp.dirname(__file__), '..'))
PY = sys.executable


# ----------------------------------------------------------------------------- seeding
def test_seeded_rng_is_reproducible_and_restores_the_global_state():
    np.random.seed(1)
    random.seed(1)
    torch.manual_seed(1)
    before = (np.random.get_state()[1].copy(), random.getstate(), torch.get_rng_state())
    with seeded_rng(123):
        a = (np.random.rand(3), random.random(), torch.rand(2))
    with seeded_rng(123):
        b = (np.random.rand(3), random.random(), torch.rand(2))
    assert np.array_equal(a[0], b[0]) and a[1] == b[1] and torch.equal(a[2], b[2])
    assert np.array_equal(np.random.get_state()[1], before[0])
    assert random.getstate() == before[1]
    assert torch.equal(torch.get_rng_state(), before[2])
    # different frames / epochs get different seeds
    assert len({sample_seed(0, e, i) for e in range(3) for i in range(50)}) == 150
    assert sample_seed(0, 1, 7) == sample_seed(0, 1, 7) != sample_seed(1, 1, 7)


def test_seeded_index_pickles_and_epoch_sampler_skips_once():
    s = SeededIndex(5, seed=42)
    t = pickle.loads(pickle.dumps(s))
    assert t == 5 and t.seed == 42 and isinstance(t, int)
    sampler = EpochSampler(list(range(6)), seed=0, epoch=2, skip=4)
    first = list(sampler)
    assert [int(i) for i in first] == [4, 5]
    assert first[0].seed == sample_seed(0, 2, 4)
    assert [int(i) for i in sampler] == list(range(6))  # the skip applies once
    assert len(sampler) == 6


class _RandomAug(Dataset):
    """Frames whose 'augmentation' draws from numpy's, Python's and torch's global RNG."""

    def __len__(self):
        return 12

    def __getitem__(self, i):
        return torch.tensor([float(i), np.random.rand(), random.random(),
                             float(torch.rand(()))])


def _load_all(num_workers, persistent, epoch):
    ds = ReliableDataset(_RandomAug())
    dl = DataLoader(ds, batch_size=3, sampler=list(range(12)), num_workers=num_workers,
                    persistent_workers=persistent)
    sampler = EpochSampler(dl.batch_sampler.sampler, seed=7)
    dl.batch_sampler.sampler = sampler
    out = []
    for e in range(epoch + 1):
        sampler.epoch = e
        out.append(torch.cat(list(dl)))
    return out


def test_augmentation_does_not_depend_on_workers():
    ref = _load_all(0, False, 1)
    for workers, persistent in ((2, False), (2, True)):
        got = _load_all(workers, persistent, 1)
        for r, g in zip(ref, got):
            assert torch.equal(r, g), (workers, persistent)
    assert not torch.equal(ref[0][:, 1:], ref[1][:, 1:])  # epochs augment differently
    assert len(torch.unique(ref[0][:, 1])) == 12  # frames augment differently


# ------------------------------------------------------------------ toy training runs
class _DropoutModel(BaseModel):

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(4, 16)
        self.drop = nn.Dropout(0.5)
        self.fc2 = nn.Linear(16, 1)

    def forward(self, inputs, labels=None, mode='tensor'):
        out = self.fc2(self.drop(torch.relu(self.fc1(inputs))))
        if mode == 'loss':
            return dict(loss=((out - labels) ** 2).mean())
        return out


class _NoisyData(Dataset):
    """8 frames; the input gets random noise (like a random augmentation)."""

    def __len__(self):
        return 8

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        x = torch.randn(4, generator=g) + torch.from_numpy(np.random.randn(4)).float()
        return dict(inputs=x, labels=torch.randn(1, generator=g))


class _Record(Hook):
    """Keeps (iteration, loss) of every training iteration."""
    priority = 'LOW'

    def __init__(self):
        self.losses = {}

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        self.losses[runner.iter + 1] = float(outputs['loss'])


class _Crash(Hook):
    """Raises in iteration ``at_iter``: after its step (``after_train_iter``, after
    every other hook) or before it (``before_train_iter``, like a data error).
    ``poison``: first set a weight to NaN."""
    priority = 'LOWEST'

    def __init__(self, at_iter, before_step=False, poison=False):
        self.at_iter = at_iter
        self.before_step = before_step
        self.poison = poison

    def _crash(self, runner):
        if runner.iter + 1 == self.at_iter:
            if self.poison:
                with torch.no_grad():
                    runner.model.fc1.weight[0, 0] = float('nan')
            raise RuntimeError('simulated crash')

    def before_train_iter(self, runner, batch_idx, data_batch=None):
        if self.before_step:
            self._crash(runner)

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        if not self.before_step:
            self._crash(runner)


def _toy_runner(work_dir, loop='ReliableEpochBasedTrainLoop', resume=False, workers=0,
                save_on_error=None):
    torch.manual_seed(0)
    train_cfg = dict(type=loop, max_epochs=3)
    if save_on_error is not None:
        train_cfg['save_on_error'] = save_on_error
    return Runner(
        model=_DropoutModel(), work_dir=str(work_dir),
        train_dataloader=dict(dataset=_NoisyData(), batch_size=2, num_workers=workers,
                              persistent_workers=workers > 0,
                              sampler=dict(type='DefaultSampler', shuffle=True),
                              collate_fn=dict(type='default_collate')),
        optim_wrapper=dict(optimizer=dict(type='AdamW', lr=1e-2)),
        param_scheduler=[dict(type='LinearLR', start_factor=0.2, by_epoch=False, begin=0,
                              end=3),
                         dict(type='MultiStepLR', milestones=[1], by_epoch=True, gamma=0.1)],
        train_cfg=train_cfg,
        default_hooks=dict(checkpoint=dict(type='CheckpointHook', interval=3,
                                           by_epoch=False),
                           logger=dict(type='LoggerHook', interval=1)),
        custom_hooks=[dict(type='RNGStateHook')],
        randomness=dict(seed=0, deterministic=True), resume=resume,
        default_scope='mmdet3d', log_level='WARNING')


def _train(runner, *hooks):
    rec = _Record()
    runner.register_hook(rec)
    for h in hooks:
        runner.register_hook(h)
    try:
        runner.train()
    except RuntimeError as err:
        assert 'simulated crash' in str(err)
    return rec.losses


def _check_resumed_run(ref_runner, ref, crashed, r2, resumed, first):
    """The crashed run up to ``first - 1`` and the resumed run from ``first`` on
    reproduce the uninterrupted run ``ref``: losses, weights, optimizer, LR."""
    assert sorted(resumed) == list(range(first, 13))  # continues at ``first``, ends at 12
    assert r2.iter == 12 and r2.epoch == 3
    for it in range(1, first):
        assert crashed[it] == ref[it]
    for it in range(first, 13):  # same loss curve: data order, augmentation, dropout, LR
        assert resumed[it] == pytest.approx(ref[it], rel=1e-6, abs=1e-7), it
    assert r2.optim_wrapper.get_lr()['lr'][0] == pytest.approx(
        ref_runner.optim_wrapper.get_lr()['lr'][0])
    for (n, p), q in zip(ref_runner.model.state_dict().items(),
                         r2.model.state_dict().values()):
        assert torch.allclose(p, q, atol=1e-6), n
    opt_a = ref_runner.optim_wrapper.optimizer.state_dict()['state']
    opt_b = r2.optim_wrapper.optimizer.state_dict()['state']
    for k in opt_a:
        assert torch.allclose(opt_a[k]['exp_avg'], opt_b[k]['exp_avg'], atol=1e-6)
        assert opt_a[k]['step'] == opt_b[k]['step']


@pytest.mark.parametrize('workers', [0, 2])
def test_mid_epoch_resume_gives_the_uninterrupted_run(tmp_path, workers):
    """Resume from the last periodic checkpoint (no checkpoint on the error)."""
    ref_runner = _toy_runner(tmp_path / 'ref', workers=workers)
    ref = _train(ref_runner)
    assert sorted(ref) == list(range(1, 13))  # 3 epochs x 4 iterations

    crashed = _train(_toy_runner(tmp_path / 'run', workers=workers, save_on_error=False),
                     _Crash(at_iter=8))
    assert max(crashed) == 8  # iter_6.pth is the last checkpoint: 2 batches into epoch 2
    assert (tmp_path / 'run' / 'last_checkpoint').read_text().endswith('iter_6.pth')
    assert not (tmp_path / 'run' / 'iter_8.pth').exists()

    r2 = _toy_runner(tmp_path / 'run', resume=True, workers=workers)
    _check_resumed_run(ref_runner, ref, crashed, r2, _train(r2), first=7)


@pytest.mark.parametrize('before_step,first', [(False, 9), (True, 8)])
def test_an_error_leaves_a_checkpoint_of_the_last_step(tmp_path, before_step, first):
    """An exception in iteration 8 writes ``iter_<N>.pth`` of the last finished step
    (8 when it is raised after the step, 7 before it, e.g. by the data loader), points
    ``last_checkpoint`` at it, is re-raised, and ``--resume`` goes on exactly."""
    ref_runner = _toy_runner(tmp_path / 'ref')
    ref = _train(ref_runner)
    crashed = _train(_toy_runner(tmp_path / 'run'), _Crash(8, before_step=before_step))
    saved = tmp_path / 'run' / f'iter_{first - 1}.pth'
    assert saved.is_file()
    assert (tmp_path / 'run' / 'last_checkpoint').read_text() == str(saved)
    assert find_resumable_checkpoint(str(tmp_path / 'run')) == str(saved)
    meta = torch.load(str(saved), weights_only=False)['meta']
    assert meta['iter'] == first - 1 and meta['epoch'] == 1
    r2 = _toy_runner(tmp_path / 'run', resume=True)
    _check_resumed_run(ref_runner, ref, crashed, r2, _train(r2), first=first)


class _RequestStop(Hook):
    priority = 'HIGHEST'  # before the other hooks of the iteration, like a signal

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        if runner.iter + 1 == 5:
            from monogae.engine import request_stop
            request_stop('stop requested')


def test_a_stop_request_ends_the_iteration_then_saves_it(tmp_path):
    """:func:`request_stop` (what the SIGTERM handler of tools/train.py calls) in
    iteration 5: its later hooks run, then SystemExit; iter_5.pth resumes exactly."""
    ref_runner = _toy_runner(tmp_path / 'ref')
    ref = _train(ref_runner)
    rec = _Record()
    runner = _toy_runner(tmp_path / 'run')
    runner.register_hook(rec)
    runner.register_hook(_RequestStop())
    with pytest.raises(SystemExit, match='stop requested'):
        runner.train()
    assert max(rec.losses) == 5  # the iteration's own later hooks ran
    assert (tmp_path / 'run' / 'last_checkpoint').read_text().endswith('iter_5.pth')
    r2 = _toy_runner(tmp_path / 'run', resume=True)
    _check_resumed_run(ref_runner, ref, rec.losses, r2, _train(r2), first=6)


def test_no_checkpoint_of_non_finite_weights_on_an_error(tmp_path):
    _train(_toy_runner(tmp_path / 'run'), _Crash(8, poison=True))
    ckpts = sorted(p.name for p in (tmp_path / 'run').iterdir() if p.suffix == '.pth')
    assert ckpts == ['iter_3.pth', 'iter_6.pth']
    assert (tmp_path / 'run' / 'last_checkpoint').read_text().endswith('iter_6.pth')


def test_no_second_checkpoint_when_the_periodic_one_exists(tmp_path):
    """A crash after the checkpoint hook of iteration 6 wrote iter_6.pth: kept as is."""
    _train(_toy_runner(tmp_path / 'run'), _Crash(6))
    ckpts = sorted(p.name for p in (tmp_path / 'run').iterdir() if p.suffix == '.pth')
    assert ckpts == ['iter_3.pth', 'iter_6.pth']


def test_plain_mmengine_loop_retrains_the_interrupted_epoch(tmp_path):
    """Negative control: mmengine's EpochBasedTrainLoop restarts the epoch."""
    _train(_toy_runner(tmp_path / 'run', loop='EpochBasedTrainLoop'), _Crash(at_iter=8))
    r2 = _toy_runner(tmp_path / 'run', loop='EpochBasedTrainLoop', resume=True)
    resumed = _train(r2)
    assert min(resumed) == 7 and r2.iter == 14  # 2 batches trained twice, 2 iterations late


def test_rng_state_round_trips_through_a_safe_checkpoint(tmp_path):
    torch.manual_seed(3)
    np.random.seed(3)
    random.seed(3)
    state = get_rng_state()
    expect = (torch.rand(3), np.random.rand(3), random.random())
    path = tmp_path / 'c.pth'
    torch.save({'rng_state': state}, str(path))
    loaded = torch.load(str(path))  # weights_only=True (torch >= 2.6) + monogae.compat
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    set_rng_state(loaded['rng_state'])
    got = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(expect[0], got[0]) and np.array_equal(expect[1], got[1])
    assert expect[2] == got[2]


# ------------------------------------------------------------ last loadable checkpoint
def _fake_ckpt(path, value):
    torch.save({'state_dict': {'w': torch.tensor([float(value)])}, 'meta': {}}, str(path))


def test_corrupt_newest_checkpoint_falls_back_to_the_previous_one(tmp_path):
    _fake_ckpt(tmp_path / 'iter_3.pth', 3)
    _fake_ckpt(tmp_path / 'iter_6.pth', 6)
    (tmp_path / 'last_checkpoint').write_text(str(tmp_path / 'iter_6.pth'))
    assert find_resumable_checkpoint(str(tmp_path)) == str(tmp_path / 'iter_6.pth')
    # truncate the newest (e.g. copied while it was being written, disk error)
    data = (tmp_path / 'iter_6.pth').read_bytes()
    (tmp_path / 'iter_6.pth').write_bytes(data[:len(data) // 2])
    assert 'corrupt' in check_checkpoint(str(tmp_path / 'iter_6.pth')) or \
        'not a torch checkpoint' in check_checkpoint(str(tmp_path / 'iter_6.pth'))
    assert find_resumable_checkpoint(str(tmp_path)) == str(tmp_path / 'iter_3.pth')
    # flip one byte inside a member: the CRC check catches it
    good = bytearray((tmp_path / 'iter_3.pth').read_bytes())
    with zipfile.ZipFile(tmp_path / 'iter_3.pth') as zf:
        info = max(zf.infolist(), key=lambda i: i.file_size)  # the pickle or the tensor
    off = info.header_offset  # local header: 30 bytes + name + extra, then the data
    start = off + 30 + int.from_bytes(good[off + 26:off + 28], 'little') + \
        int.from_bytes(good[off + 28:off + 30], 'little')
    good[start + info.file_size // 2] ^= 0xFF
    (tmp_path / 'iter_3.pth').write_bytes(bytes(good))
    assert 'CRC' in check_checkpoint(str(tmp_path / 'iter_3.pth'))
    assert find_resumable_checkpoint(str(tmp_path)) is None
    assert check_checkpoint(str(tmp_path / 'nope.pth')) == 'file not found'
    (tmp_path / 'empty.pth').write_bytes(b'')
    assert check_checkpoint(str(tmp_path / 'empty.pth')) == 'empty file'


def test_stale_temp_files_are_removed(tmp_path):
    (tmp_path / '.iter_6.pth.k2j3h4.tmp').write_bytes(b'half')
    (tmp_path / 'iter_3.pth').write_bytes(b'x')
    assert remove_stale_temp_files(str(tmp_path)) == ['.iter_6.pth.k2j3h4.tmp']
    assert sorted(p.name for p in tmp_path.iterdir()) == ['iter_3.pth']


# ------------------------------------------------- real model: SIGKILL and --resume
def _scalars(work_dir):
    """{step: record} of every run's vis_data/scalars.json in ``work_dir``."""
    out = {}
    for ts in sorted(os.listdir(work_dir)):
        f = osp.join(work_dir, ts, 'vis_data', 'scalars.json')
        if osp.isfile(f):
            with open(f) as fh:
                for line in fh:
                    rec = json.loads(line)
                    if 'loss' in rec:
                        out.setdefault(ts, {})[rec['step']] = rec
    return out


def _train_cmd(data_root, work_dir, *extra, hooks=()):
    """tools/train.py on the shrunk small config (8 iterations, checkpoints every 3)."""
    from monogae.engine.testing import tiny_train_config
    cfg = tiny_train_config(data_root, str(work_dir), max_epochs=2, extra={
        'default_hooks.checkpoint.interval': 3, 'default_hooks.checkpoint.by_epoch': False})
    cfg.custom_hooks = list(hooks)
    os.makedirs(str(work_dir), exist_ok=True)
    path = osp.join(str(work_dir), f'cfg_{len(os.listdir(str(work_dir)))}.py')
    cfg.dump(path)
    return [PY, osp.join(REPO, 'tools', 'train.py'), path, '--work-dir', str(work_dir),
            *extra]


@pytest.fixture(scope='module')
def tiny_data(tmp_path_factory):
    from monogae.engine.testing import make_tiny_dair
    return make_tiny_dair(str(tmp_path_factory.mktemp('tiny_dair')), frames=8, val_frames=2)


@pytest.mark.slow
def test_sigkill_mid_epoch_and_resume_real_model(tmp_path, tiny_data):
    env = dict(os.environ, OMP_NUM_THREADS='1')
    ref_dir, run_dir = tmp_path / 'ref', tmp_path / 'run'
    p = subprocess.run(_train_cmd(tiny_data, ref_dir), env=env, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    # 8 iterations (2 epochs x 4); SIGKILL after iteration 5 (checkpoint iter_3 saved);
    # then after resuming, SIGKILL while iter_6.pth is being written
    kill = [dict(type='SelfKillHook', at_iter=5)]
    p = subprocess.run(_train_cmd(tiny_data, run_dir, hooks=kill), env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == -9, p.stderr[-3000:]
    assert sorted(f for f in os.listdir(run_dir) if f.endswith('.pth')) == ['iter_3.pth']
    kill = [dict(type='SelfKillHook', in_save_at_iter=6)]
    p = subprocess.run(_train_cmd(tiny_data, run_dir, '--resume', hooks=kill), env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == -9, p.stderr[-3000:]
    assert any(f.endswith('.tmp') for f in os.listdir(run_dir))  # the unfinished write
    assert not (run_dir / 'iter_6.pth').exists()
    assert check_checkpoint(str(run_dir / 'iter_3.pth')) is None  # last good one
    p = subprocess.run(_train_cmd(tiny_data, run_dir, '--resume'), env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert 'resumed epoch: 0, iter: 3' in p.stdout + p.stderr
    assert not any(f.endswith('.tmp') for f in os.listdir(run_dir))

    ref = next(iter(_scalars(ref_dir).values()))
    runs = list(_scalars(run_dir).values())
    # killed right after iteration 5 (before its log line); resumed at 3, killed while
    # saving iter_6; resumed at 3 again and finished
    assert [sorted(r) for r in runs] == [[1, 2, 3, 4], [4, 5, 6], [4, 5, 6, 7, 8]]
    assert sorted(ref) == list(range(1, 9))
    for step, rec in list(runs[0].items()) + list(runs[2].items()):
        for key in ('loss', 'loss_depth', 'loss_cls', 'loss_ground', 'lr'):
            assert rec[key] == pytest.approx(ref[step][key], rel=1e-4, abs=1e-5), (step, key)
    final = torch.load(str(run_dir / 'iter_8.pth'))
    ref_final = torch.load(str(ref_dir / 'iter_8.pth'))
    # iteration checkpoint written before the epoch's end hooks: epoch 1 (0-based) running
    assert final['meta']['iter'] == 8 and final['meta']['epoch'] == 1
    for k, v in ref_final['state_dict'].items():
        assert torch.allclose(v.float(), final['state_dict'][k].float(), atol=1e-4), k


@pytest.mark.slow
def test_sigterm_saves_the_last_iteration_and_resumes_real_model(tmp_path, tiny_data):
    """SIGTERM to tools/train.py after iteration 5 (periodic checkpoints at 3 and 6):
    it stops after that iteration with iter_5.pth, and --resume finishes the run with
    the uninterrupted run's losses."""
    env = dict(os.environ, OMP_NUM_THREADS='1')
    ref_dir, run_dir = tmp_path / 'ref', tmp_path / 'run'
    p = subprocess.run(_train_cmd(tiny_data, ref_dir), env=env, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    term = [dict(type='SelfKillHook', at_iter=5, sig='SIGTERM')]
    p = subprocess.run(_train_cmd(tiny_data, run_dir, hooks=term), env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 1, p.stderr[-3000:]
    assert 'stopped by SIGTERM' in p.stdout + p.stderr
    assert sorted(f for f in os.listdir(run_dir) if f.endswith('.pth')) == \
        ['iter_3.pth', 'iter_5.pth']
    p = subprocess.run(_train_cmd(tiny_data, run_dir, '--resume'), env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert 'resumed epoch: 1, iter: 5' in p.stdout + p.stderr
    ref = next(iter(_scalars(ref_dir).values()))
    runs = list(_scalars(run_dir).values())
    assert [sorted(r) for r in runs] == [[1, 2, 3, 4, 5], [6, 7, 8]]
    for run in runs:
        for step, rec in run.items():
            for key in ('loss', 'loss_depth', 'loss_cls', 'loss_ground', 'lr'):
                assert rec[key] == pytest.approx(ref[step][key], rel=1e-4, abs=1e-5), \
                    (step, key)


class _CountMetric(BaseMetric):
    def process(self, data_batch, data_samples):
        self.results.append(len(data_samples))

    def compute_metrics(self, results):
        return dict(n=float(sum(results)))


class _ValEpochs(Hook):
    """Training epochs after which a validation ran."""

    def __init__(self):
        self.epochs = []

    def after_val_epoch(self, runner, metrics=None):
        self.epochs.append(runner.epoch)


class _PredictModel(_DropoutModel):
    def forward(self, inputs, labels=None, mode='tensor'):
        out = super().forward(inputs, labels, mode)
        return list(out) if mode == 'predict' else out


@pytest.mark.parametrize('val_at_end, interval, want', [
    (True, 2, [2, 3]), (False, 2, [2]), (True, 3, [3]), (False, 3, []), (False, 1, [1, 2])])
def test_val_at_end_false_skips_only_the_validation_after_the_last_epoch(
        tmp_path, val_at_end, interval, want):
    """``val_at_end=False``: the validations of ``val_interval`` happen, the one after
    the last epoch does not (mmengine's loop always runs it; the main job tests the last
    checkpoint itself)."""
    data = dict(dataset=_NoisyData(), batch_size=2, num_workers=0,
                sampler=dict(type='DefaultSampler', shuffle=False),
                collate_fn=dict(type='default_collate'))
    torch.manual_seed(0)
    runner = Runner(
        model=_PredictModel(), work_dir=str(tmp_path), train_dataloader=data,
        val_dataloader=data, val_evaluator=dict(type=_CountMetric), val_cfg=dict(),
        optim_wrapper=dict(optimizer=dict(type='AdamW', lr=1e-2)),
        train_cfg=dict(type='ReliableEpochBasedTrainLoop', max_epochs=3,
                       val_interval=interval, val_at_end=val_at_end),
        default_hooks=dict(checkpoint=dict(type='CheckpointHook', interval=10)),
        default_scope='mmdet3d', log_level='WARNING')
    seen = _ValEpochs()
    runner.register_hook(seen)
    runner.train()
    assert runner.epoch == 3
    assert seen.epochs == want

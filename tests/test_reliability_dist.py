"""Distributed training and evaluation on CPU (gloo, 2 processes, torchrun).

* ``tools/dist_train.sh CONFIG 2`` trains; with the per-sample seeding of
  ``ReliableEpochBasedTrainLoop``, mmengine's DefaultSampler and ``DistLossMeanHook``,
  2 processes x batch 2 log the same losses as 1 process x batch 4 (BatchNorm frozen:
  see docs/reliability.md for why training-mode BN makes this approximate).
* ``tools/dist_test.sh`` evaluates every validation frame exactly once (odd number of
  frames: the sampler pads, ``collect_results`` drops the padding) with the same
  predictions as a single process.
* A corrupt image on one rank stops both processes with an error naming the file.
* ``DistLossMeanHook`` averages the loss terms over the processes (fast, in-process
  gloo group with one process is not enough: 2 processes via torch.multiprocessing).
"""
import copy
import json
import os
import os.path as osp
import socket
import subprocess
import sys

import pytest
import torch

REPO = osp.abspath(osp.join(osp.dirname(__file__), '..'))
PY = sys.executable


def _free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _env():
    return dict(os.environ, OMP_NUM_THREADS='1', PYTHON=PY, PORT=str(_free_port()))


# ----------------------------------------------------- DistLossMeanHook, 2 processes
def _hook_worker(rank, port, out):
    import torch.distributed as dist
    dist.init_process_group('gloo', init_method=f'tcp://127.0.0.1:{port}', rank=rank,
                            world_size=2)
    from monogae.engine import DistLossMeanHook, NonFiniteLossHook

    from types import SimpleNamespace
    messages = []
    log = SimpleNamespace(warning=messages.append, error=messages.append)
    runner = SimpleNamespace(iter=4, epoch=0, rank=rank, logger=log)

    outputs = dict(loss=torch.tensor(1.0 + rank), loss_depth=torch.tensor(2.0 * (rank + 1)),
                   acc=torch.tensor([1.0, 2.0]))
    DistLossMeanHook().after_train_iter(runner, 0, outputs=outputs)
    res = {k: v.tolist() for k, v in outputs.items()}
    # a NaN on rank 1 only: after averaging both ranks stop at the same iteration
    bad = dict(loss=torch.tensor(float('nan') if rank else 1.0))
    DistLossMeanHook().after_train_iter(runner, 0, outputs=bad)
    try:
        NonFiniteLossHook().after_train_iter(runner, 0, outputs=bad)
        res['stopped'] = False
    except FloatingPointError:
        res['stopped'] = True
    with open(osp.join(out, f'{rank}.json'), 'w') as f:
        json.dump(res, f)
    # both ranks done with their collectives before either tears gloo down, and no C++
    # static destructors at exit: one such worker aborted once in CI at its exit
    # ("terminate called without an active exception"), after its results were written
    dist.barrier()
    dist.destroy_process_group()
    os._exit(0)


@pytest.mark.slow  # ~10 s: two processes import the plugin
def test_dist_loss_mean_hook_averages_and_stops_all_ranks(tmp_path):
    import torch.multiprocessing as mp
    mp.spawn(_hook_worker, args=(_free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (json.load(open(tmp_path / f'{r}.json')) for r in (0, 1))
    assert r0['loss'] == r1['loss'] == pytest.approx(1.5)
    assert r0['loss_depth'] == pytest.approx(3.0)
    assert r0['acc'] == [1.0, 2.0]  # not a scalar: left alone
    assert r0['stopped'] and r1['stopped']


# ------------------------------------------------------------------ real model runs
@pytest.fixture(scope='module')
def tiny_data(tmp_path_factory):
    from monogae.engine.testing import make_tiny_dair
    return make_tiny_dair(str(tmp_path_factory.mktemp('dist_data')), frames=8, val_frames=3)


def _config(data_root, work_dir, batch_size, frozen_bn=True):
    from monogae.engine.testing import tiny_train_config
    extra = {'default_hooks.checkpoint.interval': 1}
    if frozen_bn:
        extra['model.backbone.norm_eval'] = True
    cfg = tiny_train_config(data_root, str(work_dir), max_epochs=2, batch_size=batch_size,
                            extra=extra)
    os.makedirs(str(work_dir), exist_ok=True)
    path = osp.join(str(work_dir), 'cfg.py')
    cfg.dump(path)
    return path


def _losses(work_dir):
    [ts] = [d for d in os.listdir(work_dir) if osp.isfile(
        osp.join(work_dir, d, 'vis_data', 'scalars.json'))]
    with open(osp.join(work_dir, ts, 'vis_data', 'scalars.json')) as f:
        return {r['step']: r for r in map(json.loads, f) if 'loss' in r}


@pytest.fixture(scope='module')
def single(tiny_data, tmp_path_factory):
    """1 process x batch 4: 2 iterations per epoch, 2 epochs."""
    wd = tmp_path_factory.mktemp('single')
    cfg = _config(tiny_data, wd, batch_size=4)
    p = subprocess.run([PY, osp.join(REPO, 'tools', 'train.py'), cfg, '--work-dir',
                        str(wd)], env=_env(), capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    return wd


@pytest.fixture(scope='module')
def single_bn(tiny_data, tmp_path_factory):
    """1 process x batch 4 with training-mode BatchNorm in the backbone."""
    wd = tmp_path_factory.mktemp('single_bn')
    cfg = _config(tiny_data, wd, batch_size=4, frozen_bn=False)
    p = subprocess.run([PY, osp.join(REPO, 'tools', 'train.py'), cfg, '--work-dir',
                        str(wd)], env=_env(), capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    return wd


@pytest.mark.slow
@pytest.mark.parametrize('frozen_bn', [True, False])
def test_dist_train_2x2_equals_1x4(tiny_data, frozen_bn, request, tmp_path):
    """Frozen BatchNorm, and training-mode BatchNorm (CPUSyncBatchNorm, the CPU
    wrapper's default: statistics over both processes' frames)."""
    single = request.getfixturevalue('single' if frozen_bn else 'single_bn')
    tol = 1e-5 if frozen_bn else 1e-4
    wd = tmp_path / 'dist'
    cfg = _config(tiny_data, wd, batch_size=2, frozen_bn=frozen_bn)
    p = subprocess.run(['bash', osp.join(REPO, 'tools', 'dist_train.sh'), cfg, '2',
                        '--work-dir', str(wd)], env=_env(), capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    out = p.stdout + p.stderr
    assert "'backend': 'gloo'" in out or 'backend=gloo' in out or 'gloo' in out
    ref, got = _losses(single), _losses(wd)
    assert sorted(ref) == sorted(got) == [1, 2, 3, 4]
    for step in ref:
        for key in ('loss', 'loss_cls', 'loss_bbox', 'loss_depth', 'loss_ground'):
            # measured: equal to ~1e-7 (float rounding of the DDP gradient average);
            # with the BatchNorm statistics summed in another order ~1e-5 by step 3
            # (per-process statistics instead: 9 % off at step 1, the check bites)
            assert got[step][key] == pytest.approx(ref[step][key], rel=tol), (step, key)
    a = torch.load(str(single / 'epoch_2.pth'))['state_dict']
    b = torch.load(str(wd / 'epoch_2.pth'))['state_dict']
    assert a.keys() == b.keys()
    diffs = [float((a[k].float() - b[k].float()).abs().max()) for k in a
             if a[k].is_floating_point()]
    assert max(diffs) < (1e-4 if frozen_bn else 1e-3)


def _test_cmd(cfg, ckpt, work_dir, nproc, submission):
    opts = ['--cfg-options', f'test_evaluator.submission_prefix={submission}']
    if nproc == 1:
        return [PY, osp.join(REPO, 'tools', 'test.py'), cfg, ckpt, '--work-dir',
                str(work_dir)] + opts
    return ['bash', osp.join(REPO, 'tools', 'dist_test.sh'), cfg, ckpt, str(nproc),
            '--work-dir', str(work_dir)] + opts


def _read_dir(d):
    return {f: open(osp.join(d, f)).read() for f in sorted(os.listdir(d))}


@pytest.mark.slow
def test_dist_test_evaluates_every_frame_once(tiny_data, single, tmp_path):
    cfg = osp.join(str(single), 'cfg.py')
    ckpt = str(single / 'epoch_2.pth')
    res = {}
    for n in (1, 2):
        sub = tmp_path / f'sub{n}'
        p = subprocess.run(_test_cmd(cfg, ckpt, tmp_path / f't{n}', n, sub), env=_env(),
                           capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, p.stderr[-3000:]
        out = p.stdout + p.stderr
        assert 'frames: 3' in out and 'have no prediction' not in out
        res[n] = _read_dir(sub)
    # 3 frames on 2 processes: the sampler pads rank 1 with a repeat of frame 0, which
    # collect_results drops; the metric raises on a frame predicted twice
    assert sorted(res[1]) == sorted(res[2]) == ['000008.txt', '000009.txt', '000010.txt']
    assert res[1] == res[2]


@pytest.mark.slow
def test_dist_test_corrupt_image_on_one_rank_stops_both(tiny_data, single, tmp_path):
    import shutil
    data = tmp_path / 'data_copy'
    shutil.copytree(osp.dirname(osp.dirname(tiny_data)), data)
    root = str(data / 'data') + os.sep
    cfg = _config(root, tmp_path / 'w', batch_size=2)
    bad = data / 'raw' / 'image' / '000009.jpg'  # val index 1: rank 1's first frame
    bad.write_bytes(b'not an image')
    p = subprocess.run(_test_cmd(cfg, str(single / 'epoch_2.pth'), tmp_path / 't', 2,
                                 tmp_path / 'sub'), env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert p.returncode != 0
    out = p.stdout + p.stderr
    assert str(bad) in out and 'cannot be decoded' in out


# --------------------------------------------- CPUSyncBatchNorm: 2 x batch 1 = 1 x batch 2
def _bn_reference():
    """(conv + BatchNorm2d with non-trivial affine parameters, input (2, 3, 6, 7),
    weights of the output for a loss), the same on every call."""
    torch.manual_seed(0)
    ref = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
    with torch.no_grad():
        ref[1].weight.uniform_(0.5, 1.5)
        ref[1].bias.uniform_(-0.5, 0.5)
    return ref, torch.randn(2, 3, 6, 7) * 3 + 1, torch.randn(2, 4, 4, 5)


def _sync_bn_worker(rank, port, out):
    import torch.distributed as dist
    torch.set_num_threads(1)
    dist.init_process_group('gloo', init_method=f'tcp://127.0.0.1:{port}', rank=rank,
                            world_size=2)
    from monogae.engine.sync_bn import convert_cpu_sync_bn
    ref, x, r = _bn_reference()
    net = convert_cpu_sync_bn(copy.deepcopy(ref))
    xr = x[rank:rank + 1].clone().requires_grad_(True)
    y = net(xr)
    (y * r[rank:rank + 1]).sum().backward()
    res = dict(y=y.detach().tolist(), dx=xr.grad.tolist(),
               dw=net[1].weight.grad.tolist(), db=net[1].bias.grad.tolist(),
               dconv=net[0].weight.grad.flatten().tolist(),
               rm=net[1].running_mean.tolist(), rv=net[1].running_var.tolist(),
               kind=type(net[1]).__name__)
    net.eval()
    res['eval'] = net(x[rank:rank + 1]).detach().tolist()
    with open(osp.join(out, f'{rank}.json'), 'w') as f:
        json.dump(res, f)
    # both ranks done with their collectives before either tears gloo down, and no C++
    # static destructors at exit: one such worker aborted once in CI at its exit
    # ("terminate called without an active exception"), after its results were written
    dist.barrier()
    dist.destroy_process_group()
    os._exit(0)


def test_cpu_sync_batchnorm_two_processes_equal_one_batch(tmp_path):
    """CPUSyncBatchNorm on 2 gloo processes x 1 frame: outputs, input gradients,
    running statistics equal nn.BatchNorm2d on the batch of 2; the parameter gradients
    summed over the processes equal the batch's (DDP averages them; the losses of
    the processes add up to the batch's loss here)."""
    import torch.multiprocessing as mp
    mp.spawn(_sync_bn_worker, args=(_free_port(), str(tmp_path)), nprocs=2, join=True)
    got = [json.load(open(tmp_path / f'{r}.json')) for r in (0, 1)]
    assert got[0]['kind'] == 'CPUSyncBatchNorm'
    ref, x, r = _bn_reference()
    x.requires_grad_(True)
    y = ref(x)
    (y * r).sum().backward()

    def t(key):
        return torch.tensor([g[key] for g in got])

    assert torch.allclose(t('y')[:, 0], y.detach(), atol=1e-5)
    assert torch.allclose(t('dx')[:, 0], x.grad, atol=1e-5)
    for key, want in (('dw', ref[1].weight.grad), ('db', ref[1].bias.grad),
                      ('dconv', ref[0].weight.grad.flatten())):
        assert torch.allclose(t(key).sum(0), want, atol=1e-4), key
    for rank in (0, 1):
        assert torch.allclose(torch.tensor(got[rank]['rm']), ref[1].running_mean, atol=1e-6)
        assert torch.allclose(torch.tensor(got[rank]['rv']), ref[1].running_var, atol=1e-5)
    ref.eval()
    assert torch.allclose(t('eval')[:, 0], ref(x).detach(), atol=1e-5)
    # per-process statistics (plain BatchNorm on one frame) would differ: the check bites
    solo = copy.deepcopy(ref).train()
    assert not torch.allclose(solo(x[:1]).detach(), y[:1].detach(), atol=1e-3)

"""Bad input during training and testing: what the user sees (docs/reliability.md).

Each test backs one or more rows of the table in docs/reliability.md.
"""
import copy
import importlib.util
import os
import os.path as osp
import pickle
import signal
import shutil

import numpy as np
import pytest
import torch
from mmengine.hooks import Hook
from mmengine.registry import init_default_scope
from torch.utils.data import DataLoader

import monogae  # noqa: F401
from mmdet3d.registry import DATASETS
from monogae.engine import ReliableDataset
from monogae.engine.testing import make_tiny_dair, tiny_train_config

REPO = osp.abspath(osp.join(osp.dirname(__file__), '..'))


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    """A private copy of a tiny synthetic data set (tests break its files)."""
    root = make_tiny_dair(str(tmp_path_factory.mktemp('bad_input')), frames=6, val_frames=3)
    return root


@pytest.fixture
def data(tiny, tmp_path):
    """A fresh copy per test: ``(data_root, raw image folder)``."""
    src = osp.dirname(osp.dirname(tiny))
    dst = tmp_path / 'ds'
    shutil.copytree(src, dst)
    return str(dst / 'data') + os.sep, str(dst / 'raw' / 'image')


def _dataset(root, split='train', **overrides):
    init_default_scope('mmdet3d')
    cfg = tiny_train_config(root, '/tmp/unused')
    dl = cfg.train_dataloader if split == 'train' else cfg.test_dataloader
    dcfg = copy.deepcopy(dl.dataset)
    dcfg.update(overrides)
    return DATASETS.build(dcfg)


def _break(path, kind):
    if kind == 'missing':
        os.remove(path)
    elif kind == 'empty':
        open(path, 'wb').close()
    elif kind == 'garbage':
        with open(path, 'wb') as f:
            f.write(b'this is not a JPEG file' * 10)
    elif kind == 'truncated':
        with open(path, 'rb') as f:
            data = f.read()
        with open(path, 'wb') as f:
            f.write(data[:len(data) // 3])
    else:
        raise ValueError(kind)


REASON = {'missing': 'No such file', 'empty': 'empty', 'garbage': 'cannot be decoded',
          'truncated': 'cannot be decoded'}


# ------------------------------------------------------------------- bad image files
@pytest.mark.parametrize('split', ['train', 'test'])
@pytest.mark.parametrize('kind', ['missing', 'empty', 'garbage', 'truncated'])
def test_bad_image_names_the_file(data, split, kind):
    root, images = data
    # (without the training set's sample cache, which would hand out the frame read
    # before the file broke; the cached case is the test below)
    ds = _dataset(root, split, cache_samples=False)
    idx = 1
    path = ds.get_data_info(idx)['img_path']
    assert ds[idx] is not None
    _break(path, kind)
    with pytest.raises(RuntimeError) as e:
        ds[idx]
    msg = str(e.value)
    assert path in msg and REASON[kind] in msg
    assert f"frame {ds.get_data_info(idx)['frame_id']}" in msg


@pytest.mark.parametrize('kind', ['missing', 'truncated'])
def test_bad_image_names_the_file_with_the_sample_cache(data, kind):
    """cache_samples=True (the main job's training set): a frame whose image is bad
    when it is first prepared fails with the same message (a miss runs the pipeline);
    a frame prepared before stays as it was read."""
    root, images = data
    ds = _dataset(root, 'train', cache_samples=True)
    assert ds.sample_cache is not None
    good, bad = 0, 2
    for seed in range(8):  # both flips of the good frame cached (a draw per call)
        np.random.seed(seed)
        assert ds[good] is not None
    assert ds.sample_cache.num_cached == 2
    path = ds.get_data_info(bad)['img_path']
    _break(path, kind)
    with pytest.raises(RuntimeError) as e:
        ds[bad]
    assert path in str(e.value) and REASON[kind] in str(e.value)
    _break(ds.get_data_info(good)['img_path'], kind)
    assert ds[good] is not None


class _Alarm:
    """Fail instead of hanging (SIGALRM after ``seconds``)."""

    def __init__(self, seconds):
        self.seconds = seconds

    def __enter__(self):
        def boom(*_):
            raise TimeoutError(f'no answer within {self.seconds} s: hang')
        self.old = signal.signal(signal.SIGALRM, boom)
        signal.alarm(self.seconds)

    def __exit__(self, *exc):
        signal.alarm(0)
        signal.signal(signal.SIGALRM, self.old)


def test_bad_image_in_a_worker_raises_in_the_main_process(data):
    root, images = data
    ds = _dataset(root, 'test')
    path = ds.get_data_info(2)['img_path']
    _break(path, 'garbage')
    dl = DataLoader(ds, batch_size=1, num_workers=2, collate_fn=lambda b: b)
    batches = iter(dl)
    try:
        with _Alarm(60), pytest.raises(RuntimeError) as e:
            for _ in batches:
                pass
        msg = str(e.value)
    finally:
        batches._shutdown_workers()  # now, not when the traceback is collected
    assert 'Caught RuntimeError in DataLoader worker process' in msg
    assert path in msg and 'cannot be decoded' in msg


# ------------------------------------------------------------------- counted skips
def test_bad_frames_are_skipped_counted_and_logged(data, monkeypatch):
    root, images = data
    ds = _dataset(root, 'train')
    paths = [ds.get_data_info(i)['img_path'] for i in range(len(ds))]
    _break(paths[2], 'missing')
    logged = []
    import monogae.engine.loops as loops
    monkeypatch.setattr(loops, 'print_log', lambda msg, **kw: logged.append(msg))
    wrapped = ReliableDataset(ds, max_bad_frames=1)
    out = [wrapped[i] for i in range(len(ds))]
    assert wrapped.num_bad_frames == 1
    # frame 2 was replaced by the next one (3)
    assert out[2]['data_samples'].img_path == paths[3]
    assert [o['data_samples'].img_path for o in out[:2]] == paths[:2]
    assert len(logged) == 1 and paths[2] in logged[0] and '(1/1 allowed)' in logged[0]
    # a second bad frame exceeds the limit: the error names it
    _break(paths[4], 'garbage')
    with pytest.raises(RuntimeError, match=r'2 bad frames, more than max_bad_frames=1') as e:
        wrapped[4]
    assert paths[4] in str(e.value)


def test_without_skips_the_first_bad_frame_raises(data):
    root, images = data
    ds = _dataset(root, 'train')
    path = ds.get_data_info(0)['img_path']
    _break(path, 'empty')
    with pytest.raises(RuntimeError, match='image file is empty') as e:
        ReliableDataset(ds)[0]
    assert path in str(e.value)


def test_skip_count_is_shared_by_workers(data):
    root, images = data
    ds = _dataset(root, 'train')
    for i in (1, 3):
        _break(ds.get_data_info(i)['img_path'], 'missing')
    wrapped = ReliableDataset(ds, max_bad_frames=5)
    dl = DataLoader(wrapped, batch_size=1, num_workers=2, collate_fn=lambda b: b)
    with _Alarm(60):
        n = sum(1 for _ in dl)
    assert n == len(ds) and wrapped.num_bad_frames == 2


# ------------------------------------------------------------------- info files
def _write_info(root, mutate, split='train'):
    path = osp.join(root, f'dair_v2x_i_infos_{split}.pkl')
    with open(path, 'rb') as f:
        info = pickle.load(f)
    mutate(info)
    with open(path, 'wb') as f:
        pickle.dump(info, f)
    return path


def _set(path_keys, value, frame=1):
    def mutate(info):
        d = info['data_list'][frame]
        for k in path_keys[:-1]:
            d = d[k]
        d[path_keys[-1]] = value
    return mutate


@pytest.mark.parametrize('mutate,match', [
    (_set(['denorm'], [0.0, float('nan'), 0.0, 7.0]), r'"denorm" must be 4 finite numbers'),
    (_set(['images', 'CAM2', 'cam2img'], [[1.0, 0.0], [0.0, 1.0]]),
     r'images.CAM2.cam2img must be a finite 4x4 matrix'),
    (_set(['images'], {}), r'no images.CAM2'),
    (lambda info: info['data_list'][1].pop('denorm'), r'field "denorm" is missing'),
    (lambda info: info['data_list'][1]['instances'][0].__setitem__(
        'bbox_3d', [0.0, 1.0, float('nan'), 4.0, 1.5, 1.8, 0.0]),
     r'bbox_3d with NaN or non-positive size'),
    (lambda info: info['data_list'][1]['instances'][0].__setitem__(
        'bbox_3d', [0.0, 1.0, 20.0, 4.0, 0.0, 1.8, 0.0]),
     r'bbox_3d with NaN or non-positive size'),
])
def test_bad_info_fields_name_the_file_and_frame(data, mutate, match):
    root, _ = data
    path = _write_info(root, mutate)
    with pytest.raises(ValueError, match=match) as e:
        ds = _dataset(root, 'train')
        for i in range(len(ds)):  # instance fields are checked when the frame is read
            ds.get_data_info(i)
    assert path in str(e.value) and '000001' in str(e.value)


def test_missing_or_corrupt_info_file(data):
    root, _ = data
    path = osp.join(root, 'dair_v2x_i_infos_train.pkl')
    with open(path, 'rb') as f:
        blob = f.read()
    with open(path, 'wb') as f:
        f.write(blob[:len(blob) // 2])
    with pytest.raises(ValueError, match='cannot read info file') as e:
        _dataset(root, 'train')
    assert path in str(e.value)
    with open(path, 'wb') as f:
        pickle.dump({'infos': []}, f)
    with pytest.raises(ValueError, match='is not an mmdet3d 1.x info file'):
        _dataset(root, 'train')
    os.remove(path)
    with pytest.raises(FileNotFoundError, match='create it with tools/create_data.py') as e:
        _dataset(root, 'train')
    assert path in str(e.value)


def test_empty_frames_are_dropped_in_training_kept_in_testing(data):
    root, _ = data
    _write_info(root, _set(['instances'], []), split='train')
    _write_info(root, _set(['instances'], []), split='val')
    train = _dataset(root, 'train')
    empty_path = train.get_data_info(1)['img_path']
    # mmdet3d's filter_empty_gt: a training frame without objects is replaced by another
    out = train[1]
    assert out['data_samples'].img_path != empty_path
    assert len(out['data_samples'].gt_instances_3d.labels_3d) > 0
    test = _dataset(root, 'test')
    assert len(test) == 3
    out = test[1]  # a frame without objects is still predicted and evaluated
    assert len(out['data_samples'].eval_ann_info['gt_bboxes_3d']) == 0


# ------------------------------------------------------------------- checkpoints given
def _tool(name):
    spec = importlib.util.spec_from_file_location(f'_tool_{name}',
                                                  osp.join(REPO, 'tools', f'{name}.py'))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_corrupt_checkpoint_given_to_the_tools_names_it(tmp_path):
    bad = tmp_path / 'epoch_3.pth'
    bad.write_bytes(b'PK\x03\x04 truncated')
    cfg = osp.join(REPO, 'configs', 'monogae_r18_synthetic.py')
    train = _tool('train')
    with pytest.raises(SystemExit, match=rf'--resume {bad}: '):
        train.build_config(train.parse_args([cfg, '--resume', str(bad),
                                             '--work-dir', str(tmp_path)]))
    test = _tool('test')
    with pytest.raises(SystemExit, match=rf'checkpoint {tmp_path / "nope.pth"}: file not found'):
        test.build_config(test.parse_args([cfg, str(tmp_path / 'nope.pth')]))


def test_auto_resume_without_checkpoint_starts_from_scratch(tmp_path):
    train = _tool('train')
    cfg = train.build_config(train.parse_args([
        osp.join(REPO, 'configs', 'monogae_r18_synthetic.py'), '--resume',
        '--work-dir', str(tmp_path)]))
    assert cfg.resume is False and cfg.load_from is None
    assert cfg.train_cfg.type == 'ReliableEpochBasedTrainLoop'
    assert {'NonFiniteLossHook', 'RNGStateHook', 'DistLossMeanHook'} <= \
        {h['type'] for h in cfg.custom_hooks}


# ------------------------------------------------------------------- NaN, real model
class _PoisonDepth(Hook):
    """Turns the last depth branch's output bias into NaN before iteration ``at``."""

    def __init__(self, at):
        self.at = at

    def before_train_iter(self, runner, batch_idx, data_batch=None):
        if runner.iter + 1 == self.at:
            model = runner.model.module if hasattr(runner.model, 'module') else runner.model
            last = model.bbox_head.depth_branches[-1]
            lin = [m for m in last.modules() if isinstance(m, torch.nn.Linear)][-1]
            with torch.no_grad():
                lin.bias.fill_(float('nan'))


def test_nan_loss_stops_the_real_model_before_a_checkpoint(data, tmp_path):
    from mmengine.runner import Runner
    root, _ = data
    cfg = tiny_train_config(root, str(tmp_path / 'w'), max_epochs=1, input_size=(128, 64),
                            extra={'default_hooks.checkpoint.interval': 1,
                                   'default_hooks.checkpoint.by_epoch': False})
    from monogae.engine import reliable_train_cfg
    reliable_train_cfg(cfg)
    runner = Runner.from_cfg(cfg)
    runner.register_hook(_PoisonDepth(at=2))
    with pytest.raises(FloatingPointError, match=r'iteration 2 \(epoch 1\): .*loss_depth=nan'):
        runner.train()
    ckpts = sorted(f for f in os.listdir(tmp_path / 'w') if f.endswith('.pth'))
    assert ckpts == ['iter_1.pth']  # iteration 2's weights were never written
    state = torch.load(str(tmp_path / 'w' / 'iter_1.pth'))
    assert all(torch.isfinite(v).all() for v in state['state_dict'].values()
               if v.is_floating_point())


# ------------------------------------------- an error mid-run leaves a checkpoint
class _DeleteImages(Hook):
    """Deletes every training image after iteration ``at`` (a data disk gone)."""

    def __init__(self, at, images):
        self.at, self.images = at, images

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        if runner.iter + 1 == self.at:
            for name in os.listdir(self.images):
                os.remove(osp.join(self.images, name))


def test_a_data_error_mid_run_leaves_a_resumable_checkpoint(data, tmp_path):
    """Frames vanish after iteration 2 of a run without periodic checkpoints: the error
    names the missing file, and iter_2.pth (weights, optimizer, iteration) is there for
    ``--resume``."""
    from mmengine.runner import Runner
    from monogae.engine import find_resumable_checkpoint, reliable_train_cfg
    root, images = data
    work = tmp_path / 'w'
    cfg = tiny_train_config(root, str(work), max_epochs=1, input_size=(128, 64),
                            extra={'default_hooks.checkpoint.interval': 100,
                                   'default_hooks.checkpoint.by_epoch': False})
    reliable_train_cfg(cfg)
    runner = Runner.from_cfg(cfg)
    runner.register_hook(_DeleteImages(2, images))
    with pytest.raises(RuntimeError, match='No such file') as e:
        runner.train()
    assert images in str(e.value)
    assert sorted(f for f in os.listdir(work) if f.endswith('.pth')) == ['iter_2.pth']
    assert find_resumable_checkpoint(str(work)) == str(work / 'iter_2.pth')
    ckpt = torch.load(str(work / 'iter_2.pth'), weights_only=False)
    assert ckpt['meta']['iter'] == 2 and ckpt['meta']['epoch'] == 0
    assert 'optimizer' in ckpt and 'param_schedulers' in ckpt
    for k, v in runner.model.state_dict().items():
        assert torch.equal(ckpt['state_dict'][k], v.cpu()), k

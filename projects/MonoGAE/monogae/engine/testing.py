"""Small data sets, configs and crash hooks for the reliability tests and tools.

* :func:`make_tiny_dair` writes a synthetic DAIR-V2X-I data set (raw layout + info files).
* :func:`tiny_train_config` loads ``configs/monogae_r18_synthetic.py`` and shrinks it
  (input 160x96, 10 queries, one block each, batch 2, no workers) so that one training
  iteration takes well under a second on a CPU core; every data path points at the
  given data root.
* :func:`tiny_config_and_checkpoint` writes such a config file and a randomly
  initialised checkpoint of its model (for the tools' end-to-end tests).
* :class:`SelfKillHook` sends SIGKILL to its own process at a chosen iteration, or
  while a checkpoint is being written, to simulate a crash (power loss, OOM killer).
"""
import os
import os.path as osp
import signal
from typing import Optional, Sequence

from mmengine.hooks import Hook
from mmdet3d.registry import HOOKS

REPO_ROOT = osp.abspath(osp.join(osp.dirname(__file__), '..', '..', '..', '..'))
SMALL_CONFIG = osp.join(REPO_ROOT, 'configs', 'monogae_r18_synthetic.py')

__all__ = ['make_tiny_dair', 'tiny_train_config', 'tiny_config_and_checkpoint',
           'SelfKillHook',
           'REPO_ROOT', 'SMALL_CONFIG']


def make_tiny_dair(out: str, frames: int = 8, val_frames: int = 4, seed: int = 0,
                   scale: float = 0.1) -> str:
    """Synthetic DAIR-V2X-I frames under ``out/raw`` and info files under ``out/data``.

    Returns the data root (``out/data/``, with a trailing slash like the configs).
    ``scale = 0.1`` writes 192x108 images.  Takes ~1 s per 10 frames.
    """
    import json

    from monogae.datasets.converters import convert_dair_v2x_i
    from monogae.datasets.synthetic import make_synthetic
    raw, data = osp.join(out, 'raw'), osp.join(out, 'data')
    make_synthetic('dair-v2x-i', raw, frames, seed=seed, scale=scale,
                   val_frames=val_frames, workers=1, verbose=False)
    ids = sorted(osp.splitext(f)[0] for f in os.listdir(osp.join(raw, 'image')))
    split = osp.join(raw, 'split.json')
    if not osp.isfile(split):
        with open(split, 'w') as f:
            json.dump({'train': ids[:frames], 'val': ids[frames:frames + val_frames]}, f)
    convert_dair_v2x_i(raw, data, split_file=split, workers=1, log=lambda *a, **k: None)
    return data + os.sep


def tiny_train_config(data_root: str, work_dir: str, max_epochs: int = 2,
                      batch_size: int = 2, num_workers: int = 0,
                      input_size: Sequence[int] = (160, 96), seed: Optional[int] = 0,
                      extra: Optional[dict] = None, config: str = SMALL_CONFIG):
    """The small config (or ``config``, same structure) shrunk for tests (module
    doc), as an mmengine ``Config``.

    Logs every iteration (``window_size=1``: ``scalars.json`` holds each iteration's
    own values); one epoch-based LR step after epoch 1; validation off (``val_begin``
    past the end).  ``extra`` is merged last (``Config.merge_from_dict`` keys, e.g.
    ``{'default_hooks.checkpoint.by_epoch': False}``).  ``cfg.dump(path)`` gives a
    config file for ``tools/train.py``/``tools/dist_train.sh``.
    """
    from mmengine.config import Config
    cfg = Config.fromfile(config)
    val_ann = osp.join(data_root, 'dair_v2x_i_infos_val.pkl')
    cfg.merge_from_dict({
        'train_dataloader.dataset.data_root': data_root,
        'val_dataloader.dataset.data_root': data_root,
        'test_dataloader.dataset.data_root': data_root,
        'val_evaluator.ann_file': val_ann,
        'test_evaluator.ann_file': val_ann,
        'train_dataloader.batch_size': batch_size,
        'train_dataloader.num_workers': num_workers,
        'train_dataloader.persistent_workers': num_workers > 0,
        'val_dataloader.num_workers': 0,
        'val_dataloader.persistent_workers': False,
        'test_dataloader.num_workers': 0,
        'test_dataloader.persistent_workers': False,
        'model.num_queries': 10,
        'model.encoder.num_layers': 1,
        'model.decoder.num_layers': 1,
        'model.test_cfg.max_per_img': 10,
        'default_hooks.logger.interval': 1,
        'log_processor.window_size': 1,
        'train_cfg.max_epochs': max_epochs,
        'train_cfg.val_begin': max_epochs + 1,
    })
    for key in ('train_dataloader', 'val_dataloader', 'test_dataloader'):
        for t in cfg[key]['dataset']['pipeline']:
            if t['type'] == 'ResizeMono3D':
                t['scale'] = (int(input_size[0]), int(input_size[1]))
    cfg.param_scheduler = [dict(type='MultiStepLR', begin=0, end=max_epochs, by_epoch=True,
                                milestones=[1], gamma=0.1)]
    cfg.work_dir = work_dir
    if seed is not None:
        cfg.randomness = dict(seed=seed, deterministic=True)
    if extra:
        cfg.merge_from_dict(extra)
    return cfg


def tiny_config_and_checkpoint(tmp_dir: str, frames: int = 1, val_frames: int = 2,
                               seed: int = 0):
    """A tiny synthetic data set under ``tmp_dir/data``, the shrunk small config dumped
    to ``tmp_dir/cfg.py`` (its work dir ``tmp_dir/wd``) and a checkpoint of its model
    at random initialisation (``torch.manual_seed(seed)``) at ``tmp_dir/random.pth``.

    Returns ``(config_path, checkpoint_path)``."""
    import torch
    from mmdet3d.registry import MODELS
    from mmdet3d.utils import register_all_modules
    root = make_tiny_dair(osp.join(tmp_dir, 'data'), frames=frames, val_frames=val_frames)
    cfg = tiny_train_config(root, osp.join(tmp_dir, 'wd'))
    config = osp.join(tmp_dir, 'cfg.py')
    cfg.dump(config)
    register_all_modules(init_default_scope=True)
    torch.manual_seed(seed)
    model = MODELS.build(cfg.model)
    ckpt = osp.join(tmp_dir, 'random.pth')
    torch.save({'state_dict': model.state_dict()}, ckpt)
    return config, ckpt


@HOOKS.register_module()
class SelfKillHook(Hook):
    """SIGKILL this process (test helper simulating a hard crash).

    Args:
        at_iter (int): kill right after this (1-based) training iteration finished,
            i.e. before any later hook (checkpoint, logger) of that iteration runs.
        sig (str): the signal of ``at_iter`` (default ``'SIGKILL'``; e.g. ``'SIGTERM'``).
        in_save_at_iter (int): kill while the checkpoint of this iteration is being
            written: after the bytes went to the temporary file, before it is renamed.
    """
    priority = 'HIGHEST'

    def __init__(self, at_iter: Optional[int] = None, in_save_at_iter: Optional[int] = None,
                 sig: str = 'SIGKILL'):
        self.at_iter = at_iter
        self.in_save_at_iter = in_save_at_iter
        self.sig = getattr(signal, sig)

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        if self.at_iter is not None and runner.iter + 1 == self.at_iter:
            os.kill(os.getpid(), self.sig)

    def before_save_checkpoint(self, runner, checkpoint):
        if self.in_save_at_iter is not None and \
                checkpoint['meta'].get('iter') == self.in_save_at_iter:
            from . import atomic_io

            def _die(*args, **kwargs):
                os.kill(os.getpid(), signal.SIGKILL)

            atomic_io.os.fsync = _die  # the process ends here, nothing to restore

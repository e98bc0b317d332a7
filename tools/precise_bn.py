"""Recompute a checkpoint's BatchNorm statistics over training frames (precise BN).

    python tools/precise_bn.py CONFIG CHECKPOINT OUT [--num-samples 200]
                               [--cfg-options k=v ...]

The same recomputation as ``PreciseBNHook`` at the end of training
(``monogae.engine.update_bn_stats``): the config's training data loader (its pipeline,
its batch size), BatchNorm layers in training mode with ``momentum=None``, everything
else in eval mode, no gradients.  Writes a copy of the checkpoint with the new
statistics to OUT (the weights are unchanged); evaluate it with ``tools/test.py``.
"""
import argparse
import copy
import os
import os.path as osp
import sys

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
sys.path.insert(0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects', 'MonoGAE'))

import torch  # noqa: E402
from mmengine.config import Config, DictAction  # noqa: E402
from mmengine.registry import init_default_scope  # noqa: E402
from mmengine.runner import Runner  # noqa: E402
from mmengine.runner.checkpoint import _load_checkpoint, _load_checkpoint_to_model  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('config')
    p.add_argument('checkpoint')
    p.add_argument('out', help='where to write the checkpoint with the new statistics')
    p.add_argument('--num-samples', type=int, default=200,
                   help='training frames to average over (whole batches)')
    p.add_argument('--workers', type=int, default=1, help='data-loader workers')
    p.add_argument('--cfg-options', nargs='+', action=DictAction,
                   help='override settings of the config, key=value')
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    for path in (args.config, args.checkpoint):
        if not osp.isfile(path):
            raise SystemExit(f'[precise_bn] {path}: no such file')
    if args.num_samples <= 0:
        raise SystemExit(f'[precise_bn] --num-samples must be > 0, got {args.num_samples}')
    import monogae  # noqa: F401  (registers the plugin)
    from mmdet3d.registry import MODELS
    from monogae.engine import update_bn_stats
    cfg = Config.fromfile(args.config)
    if args.cfg_options:
        cfg.merge_from_dict(args.cfg_options)
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    model = MODELS.build(cfg.model)
    # read once and checked before the weights are loaded (mmengine's load_checkpoint
    # is these two steps)
    ckpt = _load_checkpoint(args.checkpoint, map_location='cpu')
    if not isinstance(ckpt, dict) or 'state_dict' not in ckpt:
        raise SystemExit(f'[precise_bn] {args.checkpoint}: not an mmengine checkpoint '
                         "(no 'state_dict')")
    _load_checkpoint_to_model(model, ckpt, strict=True)
    dl_cfg = copy.deepcopy(cfg.train_dataloader)
    dl_cfg.num_workers = args.workers
    dl_cfg.persistent_workers = args.workers > 0 and dl_cfg.get('persistent_workers', False)
    loader = Runner.build_dataloader(dl_cfg, seed=0)
    batches = -(-args.num_samples // int(dl_cfg.batch_size))
    n = update_bn_stats(model, loader, batches)
    if n == 0:
        raise SystemExit('[precise_bn] no usable training batch (empty loader, or the new '
                         'statistics were not finite): nothing written')
    ckpt['state_dict'] = model.state_dict()
    os.makedirs(osp.dirname(osp.abspath(args.out)), exist_ok=True)
    torch.save(ckpt, args.out)
    print(f'[precise_bn] statistics averaged over {n} batches of '
          f'{int(dl_cfg.batch_size)}: {args.out}')


if __name__ == '__main__':
    main()

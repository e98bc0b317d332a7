"""Train a detector with mmengine's runner (mmdet3d style).

    python tools/train.py CONFIG [--work-dir DIR] [--resume [CKPT]] [--amp]
                          [--max-bad-frames N] [--cfg-options k=v ...]
                          [--launcher none|pytorch|slurm|mpi]

Reliability (docs/reliability.md): epoch-based configs train with
``ReliableEpochBasedTrainLoop`` (exact mid-epoch resume, per-sample seeded augmentation,
``--max-bad-frames``) and the ``NonFiniteLossHook``, ``RNGStateHook`` and
``DistLossMeanHook``; ``--resume`` without a path resumes from the newest checkpoint of
the work dir that passes an integrity check (corrupt ones are logged and skipped).
"""
import argparse
import logging
import os
import os.path as osp
import sys

# Idle OpenMP threads must not spin: with active waiting they starve the deformable-
# attention kernel's own threads (measured: 2.7x slower training steps on 2 cores).
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

sys.path.insert(0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects', 'MonoGAE'))

from mmengine.config import DictAction  # noqa: E402
from mmengine.logging import print_log  # noqa: E402
from mmengine.registry import RUNNERS  # noqa: E402
from mmengine.runner import Runner  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description='Train a MonoGAE (mmdet3d) detector')
    parser.add_argument('config', help='train config file path')
    parser.add_argument('--work-dir', help='the dir to save logs and models')
    parser.add_argument('--amp', action='store_true', default=False,
                        help='enable automatic mixed precision (CUDA: fp16; CPU: bf16)')
    parser.add_argument('--auto-scale-lr', action='store_true',
                        help='enable automatically scaling LR by the total batch size')
    parser.add_argument('--resume', nargs='?', type=str, const='auto',
                        help='resume from the given checkpoint; without a path, resume '
                        'from the latest checkpoint in the work dir')
    parser.add_argument('--max-bad-frames', type=int, default=None,
                        help='skip (log and count) up to N training frames whose loading '
                        'fails, e.g. a missing or corrupt image; default: stop at the first')
    parser.add_argument('--seed', type=int, default=None, help='random seed')
    parser.add_argument('--deterministic', action='store_true',
                        help='deterministic algorithms (with --seed)')
    parser.add_argument('--cfg-options', nargs='+', action=DictAction,
                        help='override settings of the config, key=value (xxx=yyy format)')
    parser.add_argument('--launcher', choices=['none', 'pytorch', 'slurm', 'mpi'],
                        default='none', help='job launcher')
    parser.add_argument('--local_rank', '--local-rank', type=int, default=0)
    args = parser.parse_args(argv)
    if 'LOCAL_RANK' not in os.environ:
        os.environ['LOCAL_RANK'] = str(args.local_rank)
    return args


def build_config(args):
    from monogae.engine import load_run_config
    cfg = load_run_config(args.config, args.launcher, args.cfg_options, args.work_dir)
    if args.amp:
        import torch
        optim_wrapper = cfg.optim_wrapper.get('type', 'OptimWrapper')
        if optim_wrapper == 'AmpOptimWrapper':
            print_log('AMP training is already enabled in your config.', logger='current',
                      level=logging.WARNING)
        else:
            # (SkipNonFiniteOptimWrapper: the loss scaler skips non-finite steps on CUDA)
            assert optim_wrapper in ('OptimWrapper', 'SkipNonFiniteOptimWrapper'), (
                '`--amp` is only supported when the optimizer wrapper type is '
                f'`OptimWrapper` or `SkipNonFiniteOptimWrapper` but got {optim_wrapper}.')
            cfg.optim_wrapper.pop('max_consecutive_skips', None)
            cfg.optim_wrapper.type = 'AmpOptimWrapper'
            cfg.optim_wrapper.loss_scale = 'dynamic'
            if not torch.cuda.is_available():
                # CPU autocast runs in bfloat16; no loss scaling is needed.
                cfg.optim_wrapper.dtype = 'bfloat16'
                cfg.optim_wrapper.pop('loss_scale')
    if args.auto_scale_lr:
        if 'auto_scale_lr' in cfg and 'enable' in cfg.auto_scale_lr:
            cfg.auto_scale_lr.enable = True
        else:
            raise RuntimeError('Can not find "auto_scale_lr" or "auto_scale_lr.enable" '
                               'in your configuration file.')
    from monogae.engine import (check_checkpoint, find_resumable_checkpoint,
                                reliable_train_cfg, remove_stale_temp_files)
    reliable_train_cfg(cfg, max_bad_frames=args.max_bad_frames)
    if args.resume == 'auto':
        if int(os.environ.get('RANK', '0')) == 0:
            remove_stale_temp_files(cfg.work_dir)
        cfg.resume = True
        cfg.load_from = find_resumable_checkpoint(cfg.work_dir)
        if cfg.load_from is None:
            print_log(f'--resume: no loadable checkpoint in {cfg.work_dir}, training from '
                      'the start', logger='current', level=logging.WARNING)
            cfg.resume = False
    elif args.resume is not None:
        why = check_checkpoint(args.resume)
        if why is not None:
            raise SystemExit(f'error: --resume {args.resume}: {why}')
        cfg.resume = True
        cfg.load_from = args.resume
    if args.seed is not None:
        cfg.randomness = dict(seed=args.seed, deterministic=args.deterministic)
    return cfg


def main(argv=None):
    args = parse_args(argv)
    # SIGTERM (``kill``, a job scheduler's time limit): training stops after the running
    # iteration and writes its checkpoint (ReliableEpochBasedTrainLoop(save_on_error))
    from monogae.engine import stop_on_signals
    stop_on_signals()
    cfg = build_config(args)
    if 'runner_type' not in cfg:
        runner = Runner.from_cfg(cfg)
    else:
        runner = RUNNERS.build(cfg)
    runner.train()


if __name__ == '__main__':
    main()

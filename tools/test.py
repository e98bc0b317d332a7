"""Test (evaluate) a checkpoint with mmengine's runner (mmdet3d style).

    python tools/test.py CONFIG CHECKPOINT [--work-dir DIR] [--show-dir DIR]
                         [--perturb roll=0.3,pitch=0.3 | --robustness [SIGMA]]
                         [--tta | --also-tta [--tta-work-dir DIR] [--tta-metrics-json F]]
                         [--cfg-options k=v ...] [--launcher none|pytorch|slurm|mpi]

``--perturb`` inserts ``ExtrinsicPerturbation`` (seeded, reproducible) into the test
pipeline; ``--robustness`` runs the paper's protocol (roll only, pitch only, both) and
prints its table.  ``--tta`` evaluates with flip test-time augmentation instead of the
plain model; ``--also-tta`` evaluates the plain model first (with its pictures) and then,
in the same process, the same checkpoint with flip test-time augmentation (its logs in
``--tta-work-dir``, default ``WORK_DIR_tta``; its metrics in ``--tta-metrics-json``):
one start-up (imports, config, dataset) instead of two.
"""
import argparse
import copy
import os
import os.path as osp
import sys

# Idle OpenMP threads must not spin: with active waiting they starve the deformable-
# attention kernel's own threads (measured: 2.7x slower training steps on 2 cores).
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

sys.path.insert(0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects', 'MonoGAE'))

from mmengine.config import DictAction  # noqa: E402
from mmengine.registry import RUNNERS  # noqa: E402
from mmengine.runner import Runner  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description='Test (and evaluate) a MonoGAE model')
    parser.add_argument('config', help='test config file path')
    parser.add_argument('checkpoint', help='checkpoint file')
    parser.add_argument('--work-dir', help='the directory to save evaluation results')
    parser.add_argument('--show', action='store_true', help='show prediction results')
    parser.add_argument('--show-dir', help='directory where painted images are saved')
    parser.add_argument('--score-thr', type=float, default=0.1, help='bbox score threshold')
    parser.add_argument('--perturb', default=None,
                        help='camera extrinsic perturbation, e.g. roll=0.3,pitch=0.3 '
                        '(standard deviations in degrees)')
    parser.add_argument('--perturb-seed', type=int, default=0)
    parser.add_argument('--robustness', nargs='?', type=float, const=1.0, default=None,
                        help='run the robustness protocol (roll only, pitch only, both) '
                        'with this standard deviation in degrees (default 1.0)')
    parser.add_argument('--tta', action='store_true',
                        help='flip test-time augmentation (monogae.models.tta: the image '
                        'and its mirror image, predictions merged)')
    parser.add_argument('--also-tta', action='store_true',
                        help='after the plain evaluation, also evaluate with flip test-time '
                        'augmentation in the same process (no pictures)')
    parser.add_argument('--tta-work-dir', default=None,
                        help='work dir of the --also-tta evaluation (default: WORK_DIR_tta)')
    parser.add_argument('--tta-metrics-json', default=None,
                        help='write the --also-tta metrics to this JSON')
    parser.add_argument('--metrics-json', default=None,
                        help='also write the metrics (as the metric reports them) to this JSON')
    parser.add_argument('--cfg-options', nargs='+', action=DictAction,
                        help='override settings of the config, key=value (xxx=yyy format)')
    parser.add_argument('--launcher', choices=['none', 'pytorch', 'slurm', 'mpi'],
                        default='none', help='job launcher')
    parser.add_argument('--local_rank', '--local-rank', type=int, default=0)
    args = parser.parse_args(argv)
    if args.also_tta and (args.tta or args.robustness is not None):
        parser.error('--also-tta adds a flip test-time augmentation evaluation to the plain '
                     'one: not with --tta or --robustness')
    if (args.tta_work_dir or args.tta_metrics_json) and not args.also_tta:
        parser.error('--tta-work-dir and --tta-metrics-json need --also-tta')
    if 'LOCAL_RANK' not in os.environ:
        os.environ['LOCAL_RANK'] = str(args.local_rank)
    return args


def trigger_visualization_hook(cfg, args):
    """Draw with the plugin's visualisation hook (boxes, BEV, ground map, attention)."""
    default_hooks = cfg.setdefault('default_hooks', {})
    vis = dict(type='MonoGAEVisualizationHook', draw=True, score_thr=args.score_thr)
    old = default_hooks.get('visualization', None) or {}
    if old.get('type') == 'MonoGAEVisualizationHook':
        vis = dict(old, **vis)
    if args.show:
        vis['show'] = True
    if args.show_dir:
        vis['test_out_dir'] = osp.abspath(args.show_dir)
    default_hooks['visualization'] = vis
    return cfg


def build_config(args):
    from monogae.engine import load_run_config
    cfg = load_run_config(args.config, args.launcher, args.cfg_options, args.work_dir)
    from monogae.engine import check_checkpoint
    why = check_checkpoint(args.checkpoint)
    if why is not None:
        raise SystemExit(f'error: checkpoint {args.checkpoint}: {why}')
    cfg.load_from = args.checkpoint
    if args.tta:
        from monogae.models.tta import flip_tta_config
        flip_tta_config(cfg)
    if args.show or args.show_dir:
        cfg = trigger_visualization_hook(cfg, args)
    return one_pass_test_loader(cfg)


def one_pass_test_loader(cfg):
    """The test loader's workers end with its one pass (``persistent_workers=False``).

    A test runs the loader once, so persistent workers gain nothing; where several
    evaluations run in one process (``--also-tta``, ``--robustness``), a persistent
    worker of an earlier one is only shut down when its loader is collected, and that
    shutdown waited out the data loader's 5-s join timeout (measured with
    ``--also-tta``: 5.3 s of a 38.6-s run; 0.2 s without persistence, the same
    metrics)."""
    loader = cfg.get('test_dataloader')
    if loader is not None and loader.get('num_workers', 0):
        loader['persistent_workers'] = False
    return cfg


def run_one(cfg):
    runner = Runner.from_cfg(cfg) if 'runner_type' not in cfg else RUNNERS.build(cfg)
    return runner.test()


def _dump(metrics, path):
    if path:
        import json
        os.makedirs(osp.dirname(osp.abspath(path)), exist_ok=True)
        with open(path, 'w') as f:
            json.dump(metrics, f, indent=2, sort_keys=True, default=float)


def main(argv=None):
    args = parse_args(argv)
    cfg = build_config(args)
    import monogae  # noqa: F401  (registers the robustness helpers' transforms)
    from monogae.evaluation.robustness import (format_robustness_table,
                                               insert_extrinsic_perturbation,
                                               parse_perturb_arg)
    if args.robustness is not None:
        s = args.robustness
        settings = {'none': (0.0, 0.0), f'roll {s:g}': (s, 0.0), f'pitch {s:g}': (0.0, s),
                    f'roll+pitch {s:g}': (s, s)}
        results = {}
        for name, (roll, pitch) in settings.items():
            c = copy.deepcopy(cfg)
            if roll or pitch:
                insert_extrinsic_perturbation(c, roll, pitch, seed=args.perturb_seed)
            c.work_dir = osp.join(cfg.work_dir, 'robustness', name.replace(' ', '_'))
            results[name] = run_one(c)
        print(format_robustness_table(results))
        _dump(results, args.metrics_json)
        return results
    if args.perturb:
        p = parse_perturb_arg(args.perturb)
        if 'seed' not in args.perturb:
            p['seed'] = args.perturb_seed
        insert_extrinsic_perturbation(cfg, **p)
        print(f'[test] extrinsic perturbation: {p}')
    metrics = run_one(cfg)
    _dump(metrics, args.metrics_json)
    if args.also_tta:
        tta_args = tta_evaluation_args(args, cfg.work_dir)
        tta_cfg = build_config(tta_args)
        if args.perturb:
            insert_extrinsic_perturbation(tta_cfg, **p)
        print('[test] the same checkpoint with flip test-time augmentation '
              f'(work dir {tta_cfg.work_dir})')
        metrics_tta = run_one(tta_cfg)
        _dump(metrics_tta, args.tta_metrics_json)
        return metrics, metrics_tta
    return metrics


def tta_evaluation_args(args, work_dir):
    """The arguments of ``--also-tta``'s second evaluation: flip TTA, no pictures, its
    own work dir (``--tta-work-dir``, else ``work_dir`` + ``_tta``)."""
    tta_args = copy.copy(args)
    tta_args.tta = True
    tta_args.also_tta = False
    tta_args.show = False
    tta_args.show_dir = None
    tta_args.work_dir = args.tta_work_dir or osp.normpath(work_dir) + '_tta'
    tta_args.metrics_json = args.tta_metrics_json
    return tta_args


if __name__ == '__main__':
    main()

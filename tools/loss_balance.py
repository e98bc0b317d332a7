"""Per-loss gradient norms on the detector's shared modules (a loss-weight diagnostic).

    python tools/loss_balance.py CONFIG [CHECKPOINT] [--batches 4] [--json OUT]
                                 [--cfg-options k=v ...]

For each loss family (``d0.loss_center``, ``loss_center`` and ``enc.loss_center`` are
one family), the L2 norm of its gradient with respect to the parameters of the
backbone, the neck, the visual encoder and the decoder, averaged over training
batches of the config's training data loader (its pipeline, its batch size), the
model in training mode (``monogae.engine.loss_gradient_norms``).  Without CHECKPOINT
the model is measured at its initialisation.  Under global gradient clipping and
Adam, a shared module learns for the losses whose gradients dominate its
parameters'; the loss values alone do not show it.
"""
import argparse
import json
import os
import os.path as osp
import sys

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
sys.path.insert(0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects', 'MonoGAE'))

import torch  # noqa: E402
from mmengine.config import Config, DictAction  # noqa: E402
from mmengine.registry import init_default_scope  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('config')
    p.add_argument('checkpoint', nargs='?', default=None)
    p.add_argument('--batches', type=int, default=4, help='training batches to average')
    p.add_argument('--seed', type=int, default=0, help='seed of the data order')
    p.add_argument('--json', default=None, help='also write the norms to this JSON file')
    p.add_argument('--cfg-options', nargs='+', action=DictAction,
                   help='override settings of the config, key=value')
    return p.parse_args(argv)


def format_table(norms, modules):
    cols = [m for m in modules if any(m in per for per in norms.values())] + ['total']
    lines = ['Gradient norm of each loss family on the shared modules (mean over batches)',
             f"{'loss':22s}" + ''.join(f'{c:>11s}' for c in cols)]
    for fam in sorted(norms, key=lambda f: -norms[f].get('total', 0.0)):
        lines.append(f'{fam:22s}' + ''.join(f"{norms[fam].get(c, 0.0):11.3f}" for c in cols))
    return '\n'.join(lines)


def main(argv=None):
    args = parse_args(argv)
    for path in (args.config, args.checkpoint):
        if path is not None and not osp.isfile(path):
            raise SystemExit(f'[loss_balance] {path}: no such file')
    if args.batches < 1:
        raise SystemExit(f'[loss_balance] --batches must be >= 1, got {args.batches}')
    import monogae  # noqa: F401  (registers the plugin)
    from mmdet3d.registry import MODELS
    from mmengine.runner import Runner
    from mmengine.runner.checkpoint import load_checkpoint
    from monogae.engine import loss_gradient_norms
    cfg = Config.fromfile(args.config)
    if args.cfg_options:
        cfg.merge_from_dict(args.cfg_options)
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    torch.manual_seed(args.seed)
    model = MODELS.build(cfg.model)
    if args.checkpoint is not None:
        load_checkpoint(model, args.checkpoint, map_location='cpu')
    else:
        model.init_weights()
    loader_cfg = dict(cfg.train_dataloader)
    loader_cfg['num_workers'] = 0
    loader_cfg['persistent_workers'] = False
    loader = Runner.build_dataloader(loader_cfg, seed=args.seed)
    modules = ('backbone', 'neck', 'encoder', 'decoder')
    norms = loss_gradient_norms(model, loader, args.batches, modules)
    print(format_table(norms, modules))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(dict(config=args.config, checkpoint=args.checkpoint,
                           batches=args.batches, norms=norms), f, indent=1)
        print(f'wrote {args.json}')
    return norms


if __name__ == '__main__':
    main()

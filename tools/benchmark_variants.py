#!/usr/bin/env python
"""Training-step time of config variants, side by side in one process.

    python tools/benchmark_variants.py CONFIG --variant NAME KEY=VALUE ... \\
        [--variant NAME2 ...] [--shape 192 320] [--batch 2] [--objects 15 8] \\
        [--threads 1] [--repeats 8] [--json OUT]

Each ``--variant`` is a name and ``--cfg-options``-style overrides of CONFIG (none: the
config itself).  The models are built with random weights (no pretrained weights) and
trained on the same fake, geometrically consistent frames
(``monogae.models.testing.make_fake_batch`` with ``--objects`` objects per frame);
their ``model.train_step`` calls (preprocess, loss, backward, the config's optimiser)
are interleaved round by round, so that the machine's drift hits every variant alike.
Prints the fp32 matmul peak of the run, each variant's median step time and its ratio
to the first variant.
"""
import argparse
import json
import os
import statistics
import sys
import time

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from benchmark import (build_model, build_optim_wrapper, load_config,  # noqa: E402
                       measure_matmul_peak)


def parse_overrides(items):
    from mmengine.config import DictAction
    action = DictAction(option_strings=['--cfg-options'], dest='o')
    ns = argparse.Namespace()
    action(None, ns, items)
    return ns.o


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('config')
    p.add_argument('--variant', nargs='+', action='append', required=True,
                   metavar=('NAME', 'KEY=VALUE'))
    p.add_argument('--shape', type=int, nargs=2, default=[192, 320], metavar=('H', 'W'))
    p.add_argument('--batch', type=int, default=2)
    p.add_argument('--objects', type=int, nargs='+', default=[15, 8],
                   help='objects per fake frame (cycled over the batch)')
    p.add_argument('--threads', type=int, default=1)
    p.add_argument('--warmup', type=int, default=2)
    p.add_argument('--repeats', type=int, default=8)
    p.add_argument('--json')
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    from monogae.models.testing import make_fake_batch
    device = torch.device('cpu')
    peak = measure_matmul_peak(device)
    print(f'matmul peak fp32: {peak:.1f} GFLOP/s ({torch.get_num_threads()} threads)')
    runs = []
    for name, *opts in args.variant:
        cfg = load_config(args.config, parse_overrides(opts) if opts else None)
        torch.manual_seed(0)
        model = build_model(cfg, device)
        model.train()
        ncls = cfg.model.get('bbox_head', {}).get('num_classes', 3)
        data = make_fake_batch(batch_size=args.batch, img_shape=args.shape,
                               num_objects=tuple(args.objects), num_classes=ncls,
                               seed=0, depth_range=(10.0, 80.0))
        runs.append(dict(name=name, opts=opts, model=model, data=data,
                         ow=build_optim_wrapper(model, cfg, False), times=[]))
    for i in range(args.warmup + args.repeats):
        for r in runs:
            t0 = time.perf_counter()
            losses = r['model'].train_step(r['data'], r['ow'])
            dt = (time.perf_counter() - t0) * 1e3
            bad = [k for k, v in losses.items()
                   if torch.is_tensor(v) and not torch.isfinite(v).all()]
            if bad:
                raise FloatingPointError(f"{r['name']}: non-finite losses {bad}")
            if i >= args.warmup:
                r['times'].append(dt)
    base = statistics.median(runs[0]['times'])
    out = dict(matmul_peak_gflops=peak, threads=torch.get_num_threads(),
               shape=args.shape, batch=args.batch, objects=args.objects, variants=[])
    for r in runs:
        med = statistics.median(r['times'])
        print(f"{r['name']:>16}: train step {med:8.1f} ms (x{med / base:.3f}) "
              f"{' '.join(r['opts'])}")
        out['variants'].append(dict(name=r['name'], options=r['opts'],
                                    train_step_ms=med, train_step_ms_all=r['times'],
                                    ratio=med / base))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == '__main__':
    main()

#!/usr/bin/env python
"""Time a config's training pipeline per frame (uncached), with the pipeline's BLAS at
one thread (``monogae.threads``, the default) and at the libraries' default, side by
side in one run.

    python tools/benchmark_pipeline.py CONFIG --data-root DIR [--frames 20] [--rounds 3]
                                       [--load 1]

``--load N`` starts N busy processes (two-thread matrix products) beside the timing,
as a training run or a second A/B run on the same cores would be.  The two settings
alternate round by round over the same frames.  Prints the mean, median and maximum
seconds a frame for each.
"""
import argparse
import multiprocessing as mp
import os.path as osp
import sys
import time

import numpy as np


def _busy(stop):
    import torch
    torch.set_num_threads(2)
    x = torch.randn(512, 512)
    while not stop.is_set():
        torch.mm(x, x)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('config')
    p.add_argument('--data-root', required=True, help="the dataset's data_root")
    p.add_argument('--frames', type=int, default=20, help='frames a round and setting')
    p.add_argument('--rounds', type=int, default=3)
    p.add_argument('--load', type=int, default=0, help='busy processes beside the timing')
    p.add_argument('--threads', type=int, default=2, help="torch's intra-op threads")
    args = p.parse_args(argv)
    if args.frames < 1 or args.rounds < 1 or args.load < 0:
        p.error('--frames and --rounds must be >= 1, --load >= 0')

    import torch
    from mmengine.config import Config
    from mmengine.registry import init_default_scope

    sys.path.insert(0, osp.dirname(osp.dirname(osp.abspath(__file__))))
    import monogae  # noqa: F401  (registers the components)
    import monogae.threads as threads
    from mmdet3d.registry import DATASETS

    torch.set_num_threads(args.threads)
    cfg = Config.fromfile(args.config)
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    ds_cfg = cfg.train_dataloader.dataset
    ds_cfg.data_root = args.data_root
    ds_cfg.cache_samples = False
    ds = DATASETS.build(ds_cfg)
    need = args.rounds * args.frames + 1
    if len(ds) < need:
        p.error(f'the dataset has {len(ds)} frames, the run needs {need}')

    def use(one_thread):  # every single_thread_blas block, on or off
        threads.set_blas_limit(one_thread)

    stop = mp.Event()
    procs = [mp.Process(target=_busy, args=(stop,), daemon=True) for _ in range(args.load)]
    for q in procs:
        q.start()
    times = {True: [], False: []}
    x = torch.randn(256, 256)
    try:
        ds[0]  # warm-up (imports, the camera points)
        for r in range(args.rounds):
            for one_thread in (False, True):
                use(one_thread)
                for i in range(1 + r * args.frames, 1 + (r + 1) * args.frames):
                    torch.mm(x, x)  # a parallel region just before, as in training
                    t = time.perf_counter()
                    ds[i]
                    times[one_thread].append(time.perf_counter() - t)
    finally:
        use(True)
        stop.set()
        for q in procs:
            q.join(5)
    print(f'{args.config}: {args.rounds} x {args.frames} frames a setting, '
          f'{args.load} busy process(es), {args.threads} torch thread(s)')
    for one_thread in (False, True):
        a = np.asarray(times[one_thread])
        name = 'one BLAS thread (default)' if one_thread else 'BLAS default threads     '
        print(f'  {name}: mean {a.mean():.3f}  median {np.median(a):.3f}  '
              f'max {a.max():.3f} s a frame')


if __name__ == '__main__':
    main()

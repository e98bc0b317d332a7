"""Training-step time under OpenMP settings (threads, wait policy, kernel threads).

    python tools/benchmark_threads.py [CONFIG] [--setting T:POLICY:KERNEL ...]
        [--shape 192 320] [--batch 2] [--rounds 3] [--steps 6] [--json OUT]

The thread count, ``OMP_WAIT_POLICY`` and the deformable-attention kernel's threads
(``pool``: its own thread pool, the default; ``omp``: torch's OpenMP team,
``MONOGAE_MSDA_OPENMP=1``) are fixed when a process starts, so every setting runs in a
process of its own: each builds the model from CONFIG with random weights and takes
``--steps`` ``model.train_step`` calls on the same fake, geometrically consistent frames
(``monogae.models.testing.make_fake_batch``) after two warm-up steps.  The settings
take turns for ``--rounds`` rounds, so that the machine's drift hits all of them alike.
Prints the fp32 matmul peak, then each setting's median step and its ratio to the first
setting.  Default settings: ``1:PASSIVE:pool 2:PASSIVE:pool 2:ACTIVE:omp``.
"""
import argparse
import json
import os
import os.path as osp
import statistics
import subprocess
import sys

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
CONFIG = osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py')
DEFAULT_SETTINGS = ('1:PASSIVE:pool', '2:PASSIVE:pool', '2:ACTIVE:omp')


def parse_setting(text):
    """'T:POLICY:KERNEL' -> (threads, policy, kernel); raises ValueError naming it."""
    parts = text.split(':')
    if len(parts) != 3 or not parts[0].isdigit() or int(parts[0]) < 1 or \
            parts[1].upper() not in ('PASSIVE', 'ACTIVE') or parts[2] not in ('pool', 'omp'):
        raise ValueError(f'--setting {text!r}: expected THREADS:PASSIVE|ACTIVE:pool|omp, '
                         'e.g. 2:ACTIVE:omp')
    return int(parts[0]), parts[1].upper(), parts[2]


def setting_env(setting, base=None):
    threads, policy, kernel = parse_setting(setting)
    env = dict(os.environ if base is None else base)
    env.update(OMP_NUM_THREADS=str(threads), OMP_WAIT_POLICY=policy,
               MONOGAE_MSDA_OPENMP='1' if kernel == 'omp' else '0')
    return env


def worker(args):
    """One process: the step times of ``--steps`` steps as JSON on stdout."""
    import time

    import torch
    sys.path.insert(0, osp.join(ROOT, 'tools'))
    from benchmark import build_model, build_optim_wrapper, load_config
    from monogae.models.testing import make_fake_batch
    torch.set_num_threads(int(os.environ['OMP_NUM_THREADS']))
    cfg = load_config(args.config, None)
    torch.manual_seed(0)
    model = build_model(cfg, torch.device('cpu'))
    model.train()
    ow = build_optim_wrapper(model, cfg, False)
    data = make_fake_batch(batch_size=args.batch, img_shape=tuple(args.shape),
                           num_objects=(15, 8), num_classes=3, seed=0,
                           depth_range=(10., 80.))
    for _ in range(2):
        model.train_step(data, ow)
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        model.train_step(data, ow)
        times.append(time.perf_counter() - t)
    print('STEPS ' + json.dumps(times))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('config', nargs='?', default=CONFIG)
    p.add_argument('--setting', nargs='+', default=list(DEFAULT_SETTINGS))
    p.add_argument('--shape', type=int, nargs=2, default=(192, 320), metavar=('H', 'W'))
    p.add_argument('--batch', type=int, default=2)
    p.add_argument('--rounds', type=int, default=3)
    p.add_argument('--steps', type=int, default=6)
    p.add_argument('--json', default=None)
    p.add_argument('--worker', action='store_true', help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker(args)
    try:
        settings = [(s, parse_setting(s)) for s in args.setting]
    except ValueError as e:
        p.error(str(e))
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    sys.path.insert(0, osp.join(ROOT, 'tools'))
    import torch
    from benchmark import measure_matmul_peak
    print(f"matmul peak fp32: {measure_matmul_peak(torch.device('cpu')):.1f} GFLOP/s "
          f'({torch.get_num_threads()} threads)', flush=True)
    times = {s: [] for s, _ in settings}
    cmd = [sys.executable, osp.abspath(__file__), args.config, '--worker', '--shape',
           *map(str, args.shape), '--batch', str(args.batch), '--steps', str(args.steps)]
    for r in range(args.rounds):
        for s, _ in settings:
            out = subprocess.run(cmd, env=setting_env(s), capture_output=True, text=True)
            lines = [ln for ln in out.stdout.splitlines() if ln.startswith('STEPS ')]
            if out.returncode or not lines:
                raise SystemExit(f'setting {s}: the worker failed (exit {out.returncode}):\n'
                                 + out.stderr[-2000:])
            times[s] += json.loads(lines[-1][6:])
            print(f'round {r + 1}: {s}: median {statistics.median(times[s]) * 1e3:.1f} ms',
                  flush=True)
    first = statistics.median(times[settings[0][0]])
    res = {}
    for s, _ in settings:
        med = statistics.median(times[s])
        res[s] = dict(median_ms=med * 1e3, ratio_to_first=med / first, steps=len(times[s]))
        print(f'{s:>16}: {med * 1e3:8.1f} ms per step (batch {args.batch}, '
              f'{args.shape[0]}x{args.shape[1]}), x{first / med:.2f} against {settings[0][0]}')
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(dict(shape=list(args.shape), batch=args.batch, settings=res), f, indent=1)
    return res


if __name__ == '__main__':
    main()

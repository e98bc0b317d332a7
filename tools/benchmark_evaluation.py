"""The main job's evaluation stage: two processes against one, side by side in one run.

    python tools/benchmark_evaluation.py CONFIG CHECKPOINT [--repeats 1] [--json OUT]
                                         [--cfg-options k=v ...]

The main job evaluates its last checkpoint twice: plainly (metrics and pictures) and with
flip test-time augmentation.  This tool times both ways of running them, as
``tools/demo.py`` would, each a fresh ``tools/test.py`` process (imports, config, model,
dataset, the KITTI evaluation and the pictures included):

* ``separate``: ``tools/test.py ... --show-dir`` then ``tools/test.py ... --tta``;
* ``merged``: ``tools/test.py ... --show-dir --also-tta`` (the main job's default).

It prints the fp32 matmul peak of the machine first (figures are only comparable on one
machine), the wall seconds of each way (alternating, ``--repeats`` times each), and
checks that both ways report the same metrics.  ``--cfg-options`` is passed to every
run (e.g. the data options of ``tools/demo.py``'s ``data_root_options``).
"""
import argparse
import json
import os
import os.path as osp
import statistics
import subprocess
import sys
import tempfile
import time

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
sys.path.insert(0, osp.join(ROOT, 'projects', 'MonoGAE'))
sys.path.insert(0, osp.join(ROOT, 'tools'))


def _run(cmd):
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f'[benchmark_evaluation] failed: {" ".join(cmd)}\n'
                         + proc.stdout[-2000:] + proc.stderr[-2000:])
    return time.perf_counter() - t


def _load(path):
    with open(path) as f:
        return json.load(f)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('config')
    p.add_argument('checkpoint')
    p.add_argument('--repeats', type=int, default=1)
    p.add_argument('--json', metavar='OUT')
    p.add_argument('--cfg-options', nargs='+', default=[])
    args = p.parse_args(argv)
    import torch

    import benchmark as bm
    peak = bm.measure_matmul_peak(torch.device('cpu'))
    print(f'matmul peak fp32: {peak:.1f} GFLOP/s')
    py = sys.executable
    opts = ['--cfg-options'] + args.cfg_options if args.cfg_options else []
    times = {'separate': [], 'merged': []}
    metrics = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for way in ('separate', 'merged'):
                d = osp.join(tmp, f'{way}{r}')
                plain = [py, 'tools/test.py', args.config, args.checkpoint, '--work-dir',
                         osp.join(d, 'test'), '--show-dir', osp.join(d, 'vis'),
                         '--metrics-json', osp.join(d, 'plain.json')]
                tta_json = osp.join(d, 'tta.json')
                if way == 'separate':
                    t = _run(plain + opts)
                    t += _run([py, 'tools/test.py', args.config, args.checkpoint, '--tta',
                               '--work-dir', osp.join(d, 'test_tta'), '--metrics-json',
                               tta_json] + opts)
                else:
                    t = _run(plain + ['--also-tta', '--tta-metrics-json', tta_json] + opts)
                times[way].append(t)
                metrics[way] = (_load(osp.join(d, 'plain.json')), _load(tta_json))
                print(f'{way:>8}: {t:.1f} s', flush=True)
    same = metrics['separate'] == metrics['merged']
    res = dict(matmul_peak_gflops=round(peak, 1),
               separate_s=round(statistics.median(times['separate']), 1),
               merged_s=round(statistics.median(times['merged']), 1),
               separate_all=[round(t, 1) for t in times['separate']],
               merged_all=[round(t, 1) for t in times['merged']],
               same_metrics=same)
    print(f"separate {res['separate_s']} s, merged {res['merged_s']} s "
          f"(median of {args.repeats}); the same metrics: {same}")
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(res, f, indent=2)
    if not same:
        raise SystemExit('[benchmark_evaluation] the two ways report different metrics')
    return res


if __name__ == '__main__':
    main()

"""Training throughput of one process against several (DDP), side by side in one run.

    python tools/benchmark_procs.py [CONFIG] [--batch 2] [--threads 2] [--procs 2]
                                    [--shape 288 480] [--repeats 10] [--json OUT]

On a small CPU machine PyTorch spreads the step of a small model badly over its threads
(many small kernels); ``P`` processes with ``T / P`` threads each, every one taking
``batch / P`` frames of the batch (mmengine's DDP over gloo, as ``tools/demo.py
--procs`` trains), may step faster.  This tool measures both on the same fake,
geometrically consistent frames (``monogae.models.testing.make_fake_batch``) with a
model built from CONFIG with random weights:

* ``single``: one process, ``--threads`` threads, ``model.train_step`` on the whole
  batch (median of ``--repeats`` after a warm-up);
* ``ddp``: ``--procs`` processes (``torch.multiprocessing``, gloo), ``threads // procs``
  threads each, ``batch // procs`` frames each, the gradient all-reduce included
  (the slowest rank's median step).

It prints the fp32 matmul peak of the machine first (figures are only comparable on
one machine), then both step times and the speed-up, and writes them as JSON with
``--json``.
"""
import argparse
import json
import os
import os.path as osp
import sys
import time

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
sys.path.insert(0, osp.join(ROOT, 'projects', 'MonoGAE'))
sys.path.insert(0, osp.join(ROOT, 'tools'))

import torch  # noqa: E402

import benchmark as bm  # noqa: E402

CONFIG = osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py')


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('config', nargs='?', default=CONFIG)
    p.add_argument('--batch', type=int, default=2, help='total batch of one step')
    p.add_argument('--threads', type=int, default=os.cpu_count() or 1,
                   help='threads in all (single: this many; ddp: split over --procs)')
    p.add_argument('--procs', type=int, default=2)
    p.add_argument('--shape', type=int, nargs=2, default=(288, 480), metavar=('H', 'W'))
    p.add_argument('--warmup', type=int, default=2)
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--no-sync-bn', action='store_true',
                   help='ddp with per-process BatchNorm (default: CPUSyncBatchNorm, as '
                        'the CPU training wrapper)')
    p.add_argument('--json', default=None)
    args = p.parse_args(argv)
    if args.procs < 2 or args.batch % args.procs:
        p.error(f'--procs must be >= 2 and split --batch {args.batch} evenly')
    return args


def _steps(cfg, shape, batch, warmup, repeats, seed, ddp=False, sync_bn=True):
    """Median seconds of ``model.train_step`` (fake frames of ``seed``)."""
    model = bm.build_model(cfg, torch.device('cpu'))
    if ddp:
        from mmengine.model import MMDistributedDataParallel
        from monogae.engine import CPUSyncBNDistributedDataParallel
        wrapper = CPUSyncBNDistributedDataParallel if sync_bn else MMDistributedDataParallel
        model = wrapper(module=model, device_ids=None, broadcast_buffers=False)
    data = bm.fake_data(cfg, shape, batch, seed=seed)
    times = bm.time_train(model, data, cfg, torch.device('cpu'), warmup, repeats)
    return bm._median(times) / 1e3


def _worker(rank, world, port, args, out):
    import torch.distributed as dist
    torch.set_num_threads(max(1, args.threads // world))
    dist.init_process_group('gloo', init_method=f'tcp://127.0.0.1:{port}', rank=rank,
                            world_size=world)
    cfg = bm.load_config(args.config)
    torch.manual_seed(0)
    sec = _steps(cfg, tuple(args.shape), args.batch // world, args.warmup, args.repeats,
                 seed=rank, ddp=True, sync_bn=not args.no_sync_bn)
    t = torch.tensor([sec])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    if rank == 0:
        with open(out, 'w') as f:
            json.dump(dict(step_s=float(t)), f)
    # every rank past its last collective before the group goes: a rank that tears
    # gloo down while the other still talks to it aborts ("terminate called without an
    # active exception", seen once in CI)
    dist.barrier()
    dist.destroy_process_group()


def run(args):
    torch.set_num_threads(args.threads)
    peak = bm.measure_matmul_peak(torch.device('cpu'))
    print(f'fp32 matmul peak: {peak:.0f} GFLOP/s ({args.threads} threads)', flush=True)
    cfg = bm.load_config(args.config)
    torch.manual_seed(0)
    t0 = time.time()
    single = _steps(cfg, tuple(args.shape), args.batch, args.warmup, args.repeats, seed=0)
    print(f'single: 1 process x {args.threads} threads, batch {args.batch}: '
          f'{single * 1e3:.0f} ms per step ({time.time() - t0:.0f} s)', flush=True)
    from torch.distributed.elastic.utils.distributed import get_free_port
    port = get_free_port()
    out = osp.join(os.environ.get('TMPDIR', '/tmp'), f'benchmark_procs_{os.getpid()}.json')
    t0 = time.time()
    torch.multiprocessing.spawn(_worker, args=(args.procs, port, args, out),
                                nprocs=args.procs, join=True)
    with open(out) as f:
        ddp = json.load(f)['step_s']
    os.remove(out)
    per = max(1, args.threads // args.procs)
    bn = 'per-process BatchNorm' if args.no_sync_bn else 'CPUSyncBatchNorm'
    print(f'ddp:    {args.procs} processes x {per} threads, batch {args.batch // args.procs} '
          f'each, {bn}: {ddp * 1e3:.0f} ms per step ({time.time() - t0:.0f} s)')
    res = dict(config=args.config, matmul_peak_gflops=round(peak, 1), batch=args.batch,
               threads=args.threads, procs=args.procs, shape=list(args.shape),
               sync_bn=not args.no_sync_bn,
               single_step_ms=round(single * 1e3, 1), ddp_step_ms=round(ddp * 1e3, 1),
               speedup=round(single / ddp, 3))
    print(f'speed-up of ddp: x{res["speedup"]:.2f}')
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(res, f, indent=2)
    return res


def main(argv=None):
    return run(parse_args(argv))


if __name__ == '__main__':
    main()

#!/usr/bin/env python
"""Benchmark a MonoGAE config: latency per stage, train step, FLOPs vs measured peak.

    python tools/benchmark.py CONFIG [--shape 512 928] [--batch 1] [--device cpu|cuda]
                              [--threads 2] [--json OUT]

Everything is measured in one run, on a model built from CONFIG with random weights
(pretrained ``init_cfg`` entries are dropped, nothing is downloaded) and fake,
geometrically consistent frames (``monogae.models.testing.make_fake_batch``):

* ``latency_ms``: inference per image (``model.test_step``: data preprocessor,
  network, post-processing) under ``torch.inference_mode``, median of ``--repeats``
  after ``--warmup`` runs; ``stages_ms``: the same runs split into preprocess,
  backbone, neck, pre_transformer, ground module, visual encoder, pre_decoder,
  decoder, head and post-processing (``other`` is the remainder).
  The timed model is a copy rewritten by ``model.optimize_for_inference()`` (conv-BN
  fusion, channels-last backbone; ``--no-optimize`` skips it), and
  ``optimized_max_abs_diff`` is the largest difference of its raw outputs from the
  original's (queries paired by their projected centre: on random weights the top-k
  query selection has near-ties; ``optimized_reselected_queries`` counts those
  selected at another cell, left out);
* ``latency_ms_before`` (CPU): the same runs with the model as built and mmcv's
  PyTorch fallback for every deformable attention ("before"), with
  ``stages_ms_before`` and ``speedup_vs_before``;
* ``train_step_ms``: ``model.train_step`` (preprocess, loss, backward, optimiser
  step of the config's ``optim_wrapper``, else AdamW) per batch;
* ``params`` / ``params_trainable``; ``gflops``: FLOPs of one inference forward per
  image counted with ``torch.utils.flop_counter.FlopCounterMode`` (matmul, conv,
  bmm, attention: 2 FLOPs per multiply-add, elementwise ops not counted) plus the
  deformable-attention sampling counted analytically (10 FLOPs per sampled channel:
  4 bilinear multiply-adds and the attention multiply-add);
* ``matmul_peak_gflops``: fp32 ``torch.mm`` throughput measured in this run on the
  same device and threads, and ``flop_utilization = gflops / latency / peak``;
* ``peak_mem_mb``: peak resident memory of the inference phase (Linux ``VmHWM``,
  reset between phases through ``/proc/self/clear_refs``; ``ru_maxrss`` otherwise),
  ``peak_mem_train_mb`` of the training phase; on CUDA ``max_memory_allocated``;
* ``pipeline_fps``: frames/s through the config's whole training pipeline
  (``train_dataloader.dataset``, refined ground map included), single process;
  ``null`` with ``pipeline_error`` when the dataset cannot be built (no data);
* ``msda_speedup`` / ``msda_max_abs_diff``: ``monogae.ops.benchmark.benchmark_msda``
  at this config's encoder shapes (see ``tools/benchmark_msda.py``).

``--amp`` adds an ``amp`` section (CUDA: fp16 autocast inference and
``AmpOptimWrapper`` training; CPU: bf16 autocast inference) with its own matmul peak.
"""
import argparse
import copy
import json
import logging
import math
import os
import platform
import resource
import statistics
import sys

# Idle OpenMP threads must not spin: with active waiting they starve the deformable-
# attention kernel's own threads (measured: 2.7x slower training steps on 2 cores).
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
import time
import traceback
from collections import defaultdict
from contextlib import contextmanager, nullcontext

import torch

STAGES = ('preprocess', 'backbone', 'neck', 'pre_transformer', 'ground', 'encoder',
          'pre_decoder', 'decoder', 'head', 'postprocess')


# ----------------------------------------------------------------------------- utils
def _sync(device):
    if device.type == 'cuda':
        torch.cuda.synchronize(device)


def _median(xs):
    return statistics.median(xs) if xs else None


class StageTimer:
    """Wraps methods of a model (instance attributes) and accumulates their wall time.

    ``stages`` maps a stage name to ``(object, attribute)``; the wrapper synchronises
    CUDA before and after, so per-stage times are exact on GPU too (at the price of
    the synchronisations).  Only the outermost timed call of a stage counts.
    """

    def __init__(self, stages, device):
        self.device = device
        self.enabled = False
        self.current = defaultdict(float)
        self._depth = defaultdict(int)
        self._restore = []
        for name, (obj, attr) in stages.items():
            if obj is None or not hasattr(obj, attr):
                continue
            self._wrap(name, obj, attr)

    def _wrap(self, name, obj, attr):
        orig = getattr(obj, attr)
        timer = self

        def timed(*args, **kwargs):
            if not timer.enabled or timer._depth[name]:
                return orig(*args, **kwargs)
            timer._depth[name] += 1
            _sync(timer.device)
            t0 = time.perf_counter()
            try:
                return orig(*args, **kwargs)
            finally:
                _sync(timer.device)
                timer.current[name] += (time.perf_counter() - t0) * 1e3
                timer._depth[name] -= 1

        had_instance_attr = attr in vars(obj)
        setattr(obj, attr, timed)
        self._restore.append((obj, attr, orig if had_instance_attr else None))

    def restore(self):
        for obj, attr, orig in reversed(self._restore):
            if orig is None:
                delattr(obj, attr)
            else:
                setattr(obj, attr, orig)
        self._restore.clear()

    def take(self):
        out = dict(self.current)
        self.current = defaultdict(float)
        return out


def model_stages(model):
    head = getattr(model, 'bbox_head', None)
    return dict(
        preprocess=(getattr(model, 'data_preprocessor', None), 'forward'),
        backbone=(getattr(model, 'backbone', None), 'forward'),
        neck=(getattr(model, 'neck', None), 'forward'),
        pre_transformer=(model, 'pre_transformer'),
        ground=(model, 'forward_ground'),
        encoder=(model, 'forward_encoder'),
        pre_decoder=(model, 'pre_decoder'),
        decoder=(model, 'forward_decoder'),
        head=(head, 'forward'),
        postprocess=(head, 'predict_by_feat'))


class PeakMemory:
    """Peak resident memory (MB) per phase; CUDA: peak allocated tensors."""

    def __init__(self, device):
        self.device = device
        self.method = 'cuda.max_memory_allocated' if device.type == 'cuda' else None

    def reset(self):
        if self.device.type == 'cuda':
            torch.cuda.reset_peak_memory_stats(self.device)
            return
        try:
            with open('/proc/self/clear_refs', 'w') as f:
                f.write('5')  # resets VmHWM (Linux >= 4.0)
            self.method = 'VmHWM'
        except OSError:
            self.method = 'ru_maxrss (process lifetime)'

    def peak_mb(self):
        if self.device.type == 'cuda':
            return torch.cuda.max_memory_allocated(self.device) / 2**20
        if self.method == 'VmHWM':
            with open('/proc/self/status') as f:
                for line in f:
                    if line.startswith('VmHWM:'):
                        return int(line.split()[1]) / 1024
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure_matmul_peak(device, dtype=torch.float32, n=None, repeats=5):
    """Best ``torch.mm`` GFLOP/s of two n x n matrices (2 n^3 FLOPs per product)."""
    if n is None:
        n = 8192 if device.type == 'cuda' else 2048
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    torch.mm(a, b)
    _sync(device)
    best = math.inf
    inner = 10 if device.type == 'cuda' else 2
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(inner):
            torch.mm(a, b)
        _sync(device)
        best = min(best, (time.perf_counter() - t0) / inner)
    return 2 * n ** 3 / best / 1e9


# ------------------------------------------------------------------------ model/data
def _drop_pretrained(node):
    """Remove ``init_cfg`` entries that would load pretrained weights (in place)."""
    if isinstance(node, dict):
        init = node.get('init_cfg')
        inits = init if isinstance(init, list) else [init]
        if any(isinstance(i, dict) and i.get('type') == 'Pretrained' for i in inits):
            node['init_cfg'] = None
        for v in node.values():
            _drop_pretrained(v)
    elif isinstance(node, (list, tuple)):
        for v in node:
            _drop_pretrained(v)


def load_config(path, cfg_options=None):
    from mmengine.config import Config
    if not os.path.isfile(path):
        raise FileNotFoundError(f'config not found: {path}')
    cfg = Config.fromfile(path)
    if cfg_options:
        cfg.merge_from_dict(cfg_options)
    if 'model' not in cfg:
        raise KeyError(f'{path}: no "model" in the config')
    return cfg


def build_model(cfg, device):
    from mmengine.registry import init_default_scope
    import monogae  # noqa: F401  (registers; patches mmcv's MSDA forward)
    from mmdet3d.registry import MODELS
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    model_cfg = copy.deepcopy(cfg.model)
    _drop_pretrained(model_cfg)
    # init_weights logs one line per parameter at INFO: keep the output readable
    from mmengine.logging import MMLogger
    mm_logger = MMLogger.get_current_instance()
    level = mm_logger.level
    mm_logger.setLevel(logging.WARNING)
    try:
        model = MODELS.build(model_cfg)
        model.init_weights()
    finally:
        mm_logger.setLevel(level)
    return model.to(device)


def fake_data(cfg, shape, batch, seed=0):
    from monogae.models.testing import make_fake_batch
    gm = cfg.model.get('ground_module') or {}
    repr_ = gm.get('ground_repr', 'refined') if isinstance(gm, dict) else 'refined'
    ncls = cfg.model.get('bbox_head', {}).get('num_classes', 3)
    return make_fake_batch(batch_size=batch, img_shape=shape, num_objects=(6, 3),
                           num_classes=ncls, ground_repr=repr_, seed=seed)


def encoder_msda_cfg(cfg):
    """(embed_dims, num_heads, num_points, num_levels) of the visual encoder."""
    try:
        sa = cfg.model.encoder.layer_cfg.self_attn_cfg
        return (sa.get('embed_dims', 256), sa.get('num_heads', 8), sa.get('num_points', 4),
                sa.get('num_levels', cfg.model.get('num_feature_levels', 4)))
    except AttributeError:
        return 256, 8, 4, 4


# ------------------------------------------------------------------------- measures
def raw_output_diff(ref_model, model, data):
    """``(max_abs_diff, reselected)``: how far the raw network outputs ('tensor' mode)
    of ``model`` are from ``ref_model``'s.

    Per-query outputs (``(L, B, Q, ...)`` tensors beside ``center``) are compared query
    by query after pairing each reference query with the other model's query of the
    nearest projected centre in the same layer and image: on random weights the dense
    scores behind the top-k query selection have near-ties that a rewrite may break
    in another order (the same cells, another order), or at the boundary (another
    cell).  ``reselected`` counts the queries without a partner within 1e-3 of the
    normalised centre (the boundary case), which are left out of the difference; when
    it is not 0 the other queries differ too, through the decoder's self-attention.
    Every other output is compared as is.
    """
    ref_model.eval()
    model.eval()
    with torch.inference_mode():
        a = ref_model(**ref_model.data_preprocessor(data, False), mode='tensor')
        b = model(**model.data_preprocessor(data, False), mode='tensor')
    ca, cb = a.get('center'), b.get('center')
    paired = torch.is_tensor(ca) and torch.is_tensor(cb) and ca.shape == cb.shape \
        and ca.dim() == 4
    perm = keep = None
    if paired:
        dist = torch.cdist(ca.float().flatten(0, 1), cb.float().flatten(0, 1))  # (LB, Q, Q)
        near, perm = dist.min(-1)
        keep = near < 1e-3
    diff, reselected = 0.0, int((~keep).sum()) if paired else 0
    for k, v in a.items():
        w = b.get(k)
        if not (torch.is_tensor(v) and torch.is_tensor(w)) or v.shape != w.shape:
            continue
        v, w = v.float(), w.float()
        if paired and v.dim() >= 3 and v.shape[:3] == ca.shape[:3]:
            v, w = v.flatten(0, 1), w.flatten(0, 1)
            idx = perm.reshape(perm.shape + (1, ) * (w.dim() - 2)).expand_as(w)
            d = (v - w.gather(1, idx)).abs()
            d = d.reshape(d.shape[:2] + (-1, ))[keep]
        else:
            d = (v - w).abs()
        if d.numel():
            diff = max(diff, d.max().item())
    return diff, reselected


def time_inference(model, data, device, warmup, repeats, autocast=None, stages=True):
    """Median-ready inference times (ms per batch) and median per-stage times."""
    timer = StageTimer(model_stages(model), device) if stages else None
    try:
        return _time_inference(model, data, device, warmup, repeats, autocast, timer)
    finally:
        if timer is not None:
            timer.restore()


def _time_inference(model, data, device, warmup, repeats, autocast, timer):
    model.eval()
    totals, per_stage = [], []
    ctx = autocast or nullcontext()
    with torch.inference_mode(), ctx:
        for i in range(warmup + repeats):
            if timer is not None:
                timer.enabled = i >= warmup
                timer.take()
            _sync(device)
            t0 = time.perf_counter()
            model.test_step(data)
            _sync(device)
            dt = (time.perf_counter() - t0) * 1e3
            if i >= warmup:
                totals.append(dt)
                if timer is not None:
                    per_stage.append(timer.take())
    if timer is not None:
        timer.enabled = False
    stages = {}
    if per_stage:
        for name in STAGES:
            vals = [s.get(name, 0.0) for s in per_stage]
            if any(v > 0 for v in vals):
                stages[name] = _median(vals)
        stages['other'] = max(0.0, _median(totals) - sum(stages.values()))
    return totals, stages


def build_optim_wrapper(model, cfg, amp):
    from mmengine.optim import build_optim_wrapper as _build
    ow_cfg = copy.deepcopy(cfg.get('optim_wrapper') or dict(
        type='OptimWrapper', optimizer=dict(type='AdamW', lr=1e-4, weight_decay=1e-4)))
    if amp:
        ow_cfg['type'] = 'AmpOptimWrapper'
        ow_cfg.setdefault('loss_scale', 'dynamic')
    return _build(model, ow_cfg)


def time_train(model, data, cfg, device, warmup, repeats, amp=False):
    model.train()
    ow = build_optim_wrapper(model, cfg, amp)
    times = []
    for i in range(warmup + repeats):
        _sync(device)
        t0 = time.perf_counter()
        losses = model.train_step(data, ow)
        _sync(device)
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    bad = [k for k, v in losses.items() if torch.is_tensor(v) and not torch.isfinite(v).all()]
    if bad:
        raise FloatingPointError(f'train_step: non-finite losses {bad}')
    model.eval()
    return times


@contextmanager
def _count_msda_flops(counter):
    """Count the deformable-attention sampling FLOPs (not seen by FlopCounterMode)."""
    from monogae.ops import modules as ops_modules
    orig = ops_modules.multi_scale_deformable_attn_fast

    def counted(value, spatial_shapes, level_start_index, loc, attn, *args):
        bs, nq, nh, nl, npt, _ = loc.shape
        counter[0] += 10 * bs * nq * nh * nl * npt * value.shape[-1]
        return orig(value, spatial_shapes, level_start_index, loc, attn, *args)

    ops_modules.multi_scale_deformable_attn_fast = counted
    try:
        yield
    finally:
        ops_modules.multi_scale_deformable_attn_fast = orig


def count_flops(model, data):
    """FLOPs of one inference (test_step) and the top-level per-module split."""
    from torch.utils.flop_counter import FlopCounterMode
    msda = [0]
    model.eval()
    fc = FlopCounterMode(display=False, depth=1)
    # grad mode on: torch's module tracker (per-module split) needs autograd nodes
    with torch.enable_grad(), _count_msda_flops(msda), fc:
        model.test_step(data)
    total = fc.get_total_flops()
    by_module = {}
    for name, ops in fc.get_flop_counts().items():
        if name == 'Global':
            continue
        by_module[name] = sum(ops.values())
    return total + msda[0], msda[0], by_module


def pipeline_throughput(cfg, frames):
    """Frames/s through ``cfg.train_dataloader.dataset``'s pipeline (one process)."""
    from mmdet3d.registry import DATASETS
    from mmengine.registry import init_default_scope
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    dl = cfg.get('train_dataloader')
    if not dl or 'dataset' not in dl:
        return None, 'config has no train_dataloader.dataset'
    try:
        dataset = DATASETS.build(copy.deepcopy(dl['dataset']))
    except Exception as exc:  # noqa: BLE001 - any failure means "no data here"
        return None, f'could not build the training dataset ({type(exc).__name__}: {exc})'
    n = len(dataset)
    if n == 0:
        return None, 'training dataset is empty'
    dataset[0]  # warm-up (lazy init, caches)
    count = min(frames, n)
    t0 = time.perf_counter()
    for i in range(count):
        dataset[(i + 1) % n]
    dt = time.perf_counter() - t0
    return count / dt, None


# ------------------------------------------------------------------------------- main
def parse_args(argv=None):
    from mmengine.config import DictAction
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('config')
    p.add_argument('--shape', type=int, nargs=2, default=[512, 928], metavar=('H', 'W'))
    p.add_argument('--batch', type=int, default=1)
    p.add_argument('--device', default='cpu', choices=['cpu', 'cuda'])
    p.add_argument('--threads', type=int, default=2, help='CPU threads (0: keep torch\'s)')
    p.add_argument('--warmup', type=int, default=2, help='untimed runs first (>= 1)')
    p.add_argument('--repeats', type=int, default=5)
    p.add_argument('--train-repeats', type=int, default=3)
    p.add_argument('--amp', action='store_true',
                   help='also measure mixed precision (CUDA fp16, CPU bf16 autocast)')
    p.add_argument('--no-train', action='store_true')
    p.add_argument('--no-flops', action='store_true')
    p.add_argument('--no-baseline', action='store_true',
                   help="skip the 'before' latency (mmcv's MSDA fallback, no "
                        "optimize_for_inference; CPU)")
    p.add_argument('--no-optimize', action='store_true',
                   help='measure inference without model.optimize_for_inference() '
                        '(conv-BN fusion, channels-last backbone)')
    p.add_argument('--no-msda', action='store_true', help='skip the MSDA micro-benchmark')
    p.add_argument('--msda-repeats', type=int, default=3)
    p.add_argument('--no-pipeline', action='store_true')
    p.add_argument('--pipeline-frames', type=int, default=20)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--json', metavar='OUT')
    p.add_argument('--cfg-options', nargs='+', action=DictAction, default=None)
    return p.parse_args(argv)


def run(args):
    import monogae  # noqa: F401
    from monogae.ops import msda as msda_mod
    from monogae.ops import is_mmcv_msda_patched
    if args.batch < 1 or args.repeats < 1:
        raise ValueError('--batch and --repeats must be >= 1')
    device = torch.device(args.device)
    if device.type == 'cuda' and not torch.cuda.is_available():
        raise RuntimeError('--device cuda: no CUDA device available')
    if device.type == 'cpu' and args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg = load_config(args.config, args.cfg_options)
    model = build_model(cfg, device)
    data = fake_data(cfg, tuple(args.shape), args.batch, args.seed)
    mem = PeakMemory(device)
    res = dict(config=args.config, shape=list(args.shape), batch=args.batch,
               device=str(device), threads=torch.get_num_threads(),
               torch=torch.__version__, machine=platform.processor() or platform.machine(),
               msda_backend=msda_mod.get_msda_backend(),
               mmcv_msda_patched=is_mmcv_msda_patched())
    if device.type == 'cuda':
        res['gpu'] = torch.cuda.get_device_name(device)
    res['params'] = sum(p.numel() for p in model.parameters())
    res['params_trainable'] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    log = lambda s: print(s, flush=True)  # noqa: E731

    # matmul peak first (same device, same threads)
    res['matmul_peak_gflops'] = measure_matmul_peak(device)
    log(f"matmul peak fp32: {res['matmul_peak_gflops']:.1f} GFLOP/s")

    # inference latency + stages (peak memory of this phase)
    mem.reset()
    # at least one warm-up: the first call pays one-off costs (oneDNN primitives,
    # allocator growth, kernel build) that would distort the comparison below
    # inference runs on a copy rewritten by optimize_for_inference (conv-BN fusion,
    # channels-last backbone); the trainable original serves the 'before' run, the
    # FLOP count and the training step
    infer_model = model
    if not args.no_optimize and hasattr(model, 'optimize_for_inference'):
        infer_model = copy.deepcopy(model).optimize_for_inference()
        res['optimized_max_abs_diff'], res['optimized_reselected_queries'] = \
            raw_output_diff(model, infer_model, data)
        log('optimize_for_inference: max abs difference of the raw outputs '
            f"{res['optimized_max_abs_diff']:.2e} (queries paired by their centre; "
            f"{res['optimized_reselected_queries']} selected at other cells: top-k "
            'near-ties of random weights, which move the others through the '
            "decoder's self-attention)")
    res['optimized'] = infer_model is not model
    totals, stages = time_inference(infer_model, data, device, max(1, args.warmup),
                                    args.repeats)
    res['peak_mem_mb'] = mem.peak_mb()
    res['peak_mem_method'] = mem.method
    res['latency_batch_ms'] = _median(totals)
    res['latency_ms'] = res['latency_batch_ms'] / args.batch
    res['latency_ms_all'] = totals
    res['stages_ms'] = stages
    log(f"latency: {res['latency_ms']:.1f} ms/image (batch {args.batch}); stages (ms): "
        + ', '.join(f'{k} {v:.1f}' for k, v in stages.items()))

    # before: every deformable attention on mmcv's PyTorch fallback, and the model
    # as built (no conv-BN fusion, NCHW backbone)
    if device.type == 'cpu' and not args.no_baseline:
        msda_mod.set_msda_backend('mmcv')
        try:
            base, base_stages = time_inference(model, data, device, 1,
                                               max(1, args.repeats // 2))
        finally:
            msda_mod.set_msda_backend(None)
        res['latency_ms_before'] = _median(base) / args.batch
        res['stages_ms_before'] = base_stages
        res['speedup_vs_before'] = res['latency_ms_before'] / res['latency_ms']
        log(f"before (mmcv's MSDA fallback, not optimized): "
            f"{res['latency_ms_before']:.1f} ms/image (x{res['speedup_vs_before']:.2f}); "
            'stages (ms): ' + ', '.join(f'{k} {v:.1f}' for k, v in base_stages.items()))

    # FLOPs and utilisation
    if not args.no_flops:
        total, msda_flops, by_module = count_flops(model, data)
        res['gflops'] = total / 1e9 / args.batch
        res['gflops_msda'] = msda_flops / 1e9 / args.batch
        res['gflops_by_module'] = {k: v / 1e9 / args.batch for k, v in by_module.items()}
        achieved = res['gflops'] / (res['latency_ms'] / 1e3)
        res['achieved_gflops_per_s'] = achieved
        res['flop_utilization'] = achieved / res['matmul_peak_gflops']
        log(f"FLOPs: {res['gflops']:.1f} GFLOP/image (MSDA {res['gflops_msda']:.2f}); "
            f"{achieved:.1f} GFLOP/s = {100 * res['flop_utilization']:.1f}% of the matmul peak")

    # training step
    if not args.no_train:
        mem.reset()
        times = time_train(model, data, cfg, device, 1, args.train_repeats)
        res['train_step_ms'] = _median(times)
        res['train_step_ms_all'] = times
        res['peak_mem_train_mb'] = mem.peak_mb()
        log(f"train step: {res['train_step_ms']:.1f} ms (batch {args.batch}), peak "
            f"{res['peak_mem_train_mb']:.0f} MB")

    # mixed precision
    if args.amp:
        amp_dtype = torch.float16 if device.type == 'cuda' else torch.bfloat16
        amp = dict(dtype=str(amp_dtype).replace('torch.', ''))
        amp['matmul_peak_gflops'] = measure_matmul_peak(device, amp_dtype)
        ac = torch.autocast(device.type, dtype=amp_dtype)
        t, st = time_inference(infer_model, data, device, max(1, args.warmup),
                               args.repeats, autocast=ac)
        amp['latency_ms'] = _median(t) / args.batch
        amp['stages_ms'] = st
        if device.type == 'cuda' and not args.no_train:
            amp['train_step_ms'] = _median(time_train(model, data, cfg, device, 1,
                                                      args.train_repeats, amp=True))
        if 'gflops' in res:
            amp['flop_utilization'] = (res['gflops'] / (amp['latency_ms'] / 1e3)
                                       / amp['matmul_peak_gflops'])
        res['amp'] = amp
        log(f"amp ({amp['dtype']}): latency {amp['latency_ms']:.1f} ms/image"
            + (f", train step {amp['train_step_ms']:.1f} ms" if 'train_step_ms' in amp else ''))

    # data pipeline
    if args.no_pipeline:
        res['pipeline_fps'] = None
        res['pipeline_error'] = 'skipped (--no-pipeline)'
    else:
        fps, err = pipeline_throughput(cfg, args.pipeline_frames)
        res['pipeline_fps'] = fps
        if err:
            res['pipeline_error'] = err
            log(f'pipeline: not measured: {err}')
        else:
            log(f'pipeline: {fps:.1f} frames/s (one process)')

    # deformable attention micro-benchmark at this config's encoder shapes
    if args.no_msda:
        res['msda_speedup'] = res['msda_max_abs_diff'] = None
    else:
        from monogae.ops.benchmark import benchmark_msda
        embed, heads, points, levels = encoder_msda_cfg(cfg)
        strides = (8, 16, 32, 64, 128, 256)[:levels]
        # the data preprocessor pads to pad_size_divisor: use the padded input shape
        div = cfg.model.get('data_preprocessor', {}).get('pad_size_divisor', 1) or 1
        padded = [int(math.ceil(s / div) * div) for s in args.shape]
        rep = benchmark_msda(img_hw=padded, batch=args.batch, embed_dims=embed,
                             num_heads=heads, num_points=points, strides=strides,
                             threads=args.threads if device.type == 'cpu' else None,
                             repeats=args.msda_repeats, warmup=1, fp64_check=False,
                             log=log)
        res['msda'] = rep
        for k in ('msda_speedup', 'msda_speedup_fwd_bwd', 'msda_max_abs_diff',
                  'msda_max_rel_diff'):
            res[k] = rep[k]
    return res


def main(argv=None):
    args = parse_args(argv)
    try:
        res = run(args)
    except (FileNotFoundError, KeyError, ValueError, RuntimeError) as exc:
        traceback.print_exc()
        sys.exit(f'benchmark: {exc}')
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, 'w') as f:
            json.dump(res, f, indent=2, default=str)
        print(f'wrote {args.json}')
    return res


if __name__ == '__main__':
    main()

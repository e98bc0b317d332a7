"""The main job: synthetic data -> converter -> training -> evaluation -> pictures.

    python tools/demo.py [--quick] [--work-dir work_dirs/demo]

Stages (each a real tool of this repository, run as a subprocess so the output is the
one a user sees when running them by hand):
  1. tools/make_synthetic.py  a synthetic DAIR-V2X-I-format dataset (train + val)
  2. tools/create_data.py     the real DAIR-V2X-I converter -> info files
  3. tools/train.py           the small CPU config with mmengine's runner
  4. tools/test.py            KITTI-style AP3D|R40 on the synthetic val split,
                              with pictures (--show-dir), then in the same process
                              with flip test-time augmentation (--also-tta)
Writes ``<work-dir>/summary.json`` (metrics as the metric reports them, wall time of each
stage, paths) and prints a results table.
"""
import argparse
import glob
import json
import os
import os.path as osp
import subprocess
import sys

# The user's own OpenMP settings, if any (read before the default below is set): the
# training and evaluation stages keep them (see stage_omp_env).
OMP_ENV_KEYS = ('OMP_WAIT_POLICY', 'MONOGAE_MSDA_OPENMP')
USER_OMP_ENV = {k: os.environ[k] for k in OMP_ENV_KEYS if k in os.environ}
# Idle OpenMP threads must not spin: with active waiting they starve the deformable-
# attention kernel's own threads (measured: 2.7x slower training steps on 2 cores).
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
import time

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
CONFIG = osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py')

# (train frames, val frames, epochs, image scale) of the two variants
VARIANTS = {
    'default': dict(frames=400, val_frames=100, epochs=12, scale=0.25, val_interval=4),
    'quick': dict(frames=16, val_frames=6, epochs=1, scale=0.25, val_interval=None),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--quick', action='store_true', help='~3-minute smoke variant')
    p.add_argument('--work-dir', default=osp.join(ROOT, 'work_dirs', 'demo'))
    p.add_argument('--frames', type=int, help='synthetic training frames')
    p.add_argument('--val-frames', type=int, help='synthetic validation frames')
    p.add_argument('--extra-frames', type=int, default=0,
                   help='further synthetic training frames, drawn after the validation '
                        'frames: more training data, the same held-out frames')
    p.add_argument('--epochs', type=int, help='training epochs')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--train-seed', type=int, default=None,
                   help='seed of the training run (default: --seed); the data stay those '
                        'of --seed (a second training run on the same data, for the '
                        'spread of an A/B row)')
    p.add_argument('--workers', type=int, default=2,
                   help='worker processes of the synthetic-data and converter stages')
    p.add_argument('--loader-workers', type=int, default=None,
                   help='data-loader worker processes of the training stage (default: the '
                        "config's; the small config: 0, the frames prepared in the "
                        'training process and cached, one per frame and flip). The '
                        'augmentation is seeded per frame, so the count does not change '
                        'the run. With the cache and no workers a step is 0.305 s against '
                        '0.393 s with 2 workers (third epoch, docs/learning.md)')
    p.add_argument('--config', default=CONFIG)
    p.add_argument('--eval-split', choices=['val', 'train'], default='val',
                   help='train: evaluate on the training frames (overfitting check)')
    p.add_argument('--no-flip', action='store_true', help='train without the random flip')
    p.add_argument('--lr', type=float, default=None, help='override the learning rate')
    p.add_argument('--no-tta', action='store_true',
                   help='skip the second evaluation of the last checkpoint with flip '
                        'test-time augmentation (tools/test.py --tta; also skipped with '
                        '--no-flip: a model trained without flips has not seen the '
                        'mirror image)')
    p.add_argument('--val-interval', type=int, default=None,
                   help='also validate every N epochs (AP against training length)')
    p.add_argument('--data-from', default=None,
                   help='work dir of an earlier run of the same variant and seed: reuse its '
                        'synthetic data and info files (stages 1-2 skipped; A/B runs)')
    p.add_argument('--procs', type=int, default=1,
                   help='training processes (torchrun, gloo without CUDA, BatchNorm '
                        'statistics over all of them; the batch is split over them, the '
                        'threads too). Default 1: on a 2-core CPU the BatchNorm '
                        'synchronisation over gloo costs more than the second process '
                        'gains (measured with tools/benchmark_procs.py: x0.88; x1.24 '
                        'with per-process BatchNorm, which learns worse)')
    p.add_argument('--resume', action='store_true',
                   help='continue the training stage of WORK_DIR from the newest checkpoint '
                        'in WORK_DIR/train (tools/train.py --resume: optimizer, schedule '
                        'and iteration restored, mid-epoch too), e.g. a long run stopped '
                        'with its session; give the other options of the first run '
                        'again. Without a checkpoint there, training starts afresh. Save '
                        'checkpoints during a long run with --cfg-options '
                        'default_hooks.checkpoint.interval=5 (the default: at the end)')
    p.add_argument('--cfg-options', nargs='+', default=[],
                   help='extra config overrides (key=value) for training and evaluation')
    return p.parse_args(argv)


def with_tta_stage(args) -> bool:
    """Whether the main job evaluates its last checkpoint a second time with flip
    test-time augmentation: not with ``--no-tta``, nor for a model trained without
    the random flip (``--no-flip``: its mirror-image view is out of its training
    distribution; measured on the overfit check: Car AP3D 66.08 -> 6.59 with it)."""
    return not (args.no_tta or args.no_flip)


def data_root_options(data_root, ann_prefix='dair_v2x_i_infos', eval_split='val'):
    """``--cfg-options`` pointing a config's dataloaders and evaluators at ``data_root``.

    (A config's ``data_root`` variable is resolved when the file is read, so each
    place that uses it is overridden.)
    """
    opts = [f'{k}_dataloader.dataset.data_root={data_root}' for k in ('train', 'val', 'test')]
    opts += [f'{k}_evaluator.ann_file={data_root}{ann_prefix}_{eval_split}.pkl'
             for k in ('val', 'test')]
    opts += [f'{k}_dataloader.dataset.ann_file={ann_prefix}_{eval_split}.pkl'
             for k in ('val', 'test')]
    return opts


def _scalars(train_dir):
    """mmengine's ``scalars.json`` records of a training run (all log folders, in order)."""
    recs = []
    for path in sorted(glob.glob(osp.join(train_dir, '*', 'vis_data', 'scalars.json'))):
        with open(path) as f:
            for line in f:
                try:
                    recs.append(json.loads(line))
                except json.JSONDecodeError:
                    continue
    return recs


def learning_curve(train_dir, iters_per_epoch, final=None):
    """Held-out AP of each validation during training against training length.

    One row per validation: ``epoch``, ``iteration`` (= epoch x iterations per epoch),
    ``train_seconds`` (training time up to that epoch, validation excluded: the sum of
    the logged mean step times x the iterations they cover) and every
    ``.../AP3D_R40_moderate@`` / ``AP2D_R40_moderate@`` metric (class/metric keys).
    ``final = (epoch, metrics)``: the evaluation of the last checkpoint, added as the
    last row unless a validation of that epoch is already there.

    The log folders of a work dir are read in order; when the iteration counter goes
    back (a run restarted in the same work dir, or resumed from an earlier
    checkpoint), what the earlier run logged from that iteration on is dropped.
    """
    rows, cum = [], {0: 0.0}  # cum: iteration -> training seconds up to it
    for rec in _scalars(train_dir):
        keys = [k for k in rec if '_R40_moderate@' in k and
                ('AP3D' in k or 'AP2D' in k)]
        if keys:
            epoch = int(rec.get('step'))
            it = epoch * iters_per_epoch
            rows = [r for r in rows if r['epoch'] != epoch]
            row = dict(epoch=epoch, iteration=it,
                       train_seconds=round(cum[max(k for k in cum if k <= it)], 1))
            row.update({k.split('/', 1)[-1]: rec[k] for k in keys})
            rows.append(row)
        elif 'iter' in rec and 'time' in rec:
            it = int(rec['iter'])
            if it <= max(cum):  # restarted or resumed: forget the later history
                cum = {k: v for k, v in cum.items() if k < it}
                rows = [r for r in rows if r['iteration'] < it]
            prev = max(cum)
            cum[it] = cum[prev] + float(rec['time']) * (it - prev)
    seconds = cum[max(cum)]
    if final is not None and (not rows or rows[-1]['epoch'] != final[0]):
        row = dict(epoch=final[0], iteration=final[0] * iters_per_epoch,
                   train_seconds=round(seconds, 1))
        row.update({k.split('/', 1)[-1]: v for k, v in final[1].items()
                    if '_R40_moderate@' in k and ('AP3D' in k or 'AP2D' in k)})
        rows.append(row)
    return rows


def plot_learning_curve(rows, out_png, cls='Car', iou='0.50', title=''):
    """Two panels: AP3D and AP2D (R40 moderate) against iterations and against
    training seconds.  Returns the path, or None without rows."""
    if not rows:
        return None
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, xkey, xlabel in ((axes[0], 'iteration', 'training iterations'),
                             (axes[1], 'train_seconds', 'training seconds')):
        xs = [0] + [r[xkey] for r in rows]
        for kind, style in (('AP3D', 'o-'), ('AP2D', 's--')):
            ys = [0.0] + [r.get(f'{cls}/{kind}_R40_moderate@{iou}', float('nan'))
                          for r in rows]
            ax.plot(xs, ys, style, label=f'{cls} {kind}|R40 moderate @{iou}')
        ax.set_xlabel(xlabel)
        ax.set_ylabel('AP (held-out frames)')
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(loc='upper left', fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png


def reuse_data(src, variant, seed):
    """``(raw, data)`` dirs of an earlier demo work dir ``src``; refuses data made with
    other settings (frames, val frames, further training frames, scale, seed of its
    ``summary.json``)."""
    src = osp.abspath(src)
    raw, data = osp.join(src, 'raw'), osp.join(src, 'data') + '/'
    for path in (osp.join(data, 'dair_v2x_i_infos_train.pkl'),
                 osp.join(data, 'dair_v2x_i_infos_val.pkl')):
        if not osp.isfile(path):
            raise SystemExit(f'[demo] --data-from {src}: {path} is missing (run the demo '
                             'there first)')
    summary = osp.join(src, 'summary.json')
    if osp.isfile(summary):
        with open(summary) as f:
            try:
                had = json.load(f).get('settings', {})
            except json.JSONDecodeError as err:
                raise SystemExit(f'[demo] --data-from: {summary} is not valid JSON ({err})')
        had.setdefault('extra_frames', 0)  # work dirs from before the option
        for key, want in (('frames', variant['frames']),
                          ('val_frames', variant['val_frames']),
                          ('extra_frames', variant.get('extra_frames', 0)),
                          ('scale', variant['scale']), ('seed', seed)):
            if key in had and had[key] != want:
                raise SystemExit(f'[demo] --data-from {src}: its data has {key}='
                                 f'{had[key]}, this run asks for {want}')
    return raw, data


# MultiStepLR's single decay (x0.1), as a fraction of the run: after 11 of the main job's
# 12 epochs (docs/learning.md, rows D11: Car AP3D 21.82 / 21.38 -> 24.57 / 23.05 for two
# training seeds against the decay at 80 %, flip TTA 29.90 -> 31.60; at 50 %: 9.05)
DECAY_AT = 0.9


def loader_options(workers):
    """``--cfg-options`` of the training data loader's worker processes (None: the
    config's); without workers no persistent workers (which need one), with workers
    persistent ones (each keeps its sample cache over the epochs)."""
    if workers is None:
        return []
    if workers < 0:
        raise SystemExit(f'[demo] --loader-workers {workers}: must be >= 0')
    return [f'train_dataloader.num_workers={workers}',
            f'train_dataloader.persistent_workers={workers > 0}']


def schedule_options(schedulers, epochs):
    """``--cfg-options`` scaling the config's first (epoch-based) scheduler to a run of
    ``epochs`` epochs: MultiStepLR decays once, at ``DECAY_AT`` of the run;
    CosineAnnealingLR spans the run, LinearLR too (one that begins later, a cooldown,
    keeps its fraction of the run: ``begin`` scaled with ``end``).  Further schedulers (the
    iteration-based warm-up) are kept."""
    first = schedulers[0] if isinstance(schedulers, (list, tuple)) else schedulers
    key = 'param_scheduler.0' if isinstance(schedulers, (list, tuple)) else \
        'param_scheduler'
    kind = first.get('type', '')
    opts = [f'{key}.end={epochs}']
    if kind == 'MultiStepLR':
        opts.append(f'{key}.milestones=[{max(1, int(round(DECAY_AT * epochs)))}]')
    elif kind == 'CosineAnnealingLR':
        opts.append(f'{key}.T_max={epochs}')
    elif kind == 'LinearLR':
        begin, end = first.get('begin', 0), first.get('end')
        if begin and end:  # a cooldown: it keeps its fraction of the run
            opts.append(f'{key}.begin={begin / end * epochs:g}')
    else:
        raise SystemExit(f'[demo] cannot scale a {kind!r} scheduler to {epochs} epochs '
                         '(MultiStepLR, CosineAnnealingLR, LinearLR)')
    return opts


# The training and evaluation stages' OpenMP settings when the user sets neither
# variable: torch's threads wait actively between parallel regions, and the
# deformable-attention kernel runs its ranges on torch's own OpenMP team instead of its
# thread pool (which spinning threads would starve).  The kernel's results do not
# depend on its threads (every range owns its outputs, no atomics), so the run is the
# same; on a 2-core host its steps take 0.41 / 0.35 s against 0.49 / 0.41 s (epochs 1
# and 2; docs/learning.md, twenty-fifth session).  Only for one training process
# without data-loader workers: spinning threads slow down processes that share the
# cores with them.
FAST_OMP_ENV = {'OMP_WAIT_POLICY': 'ACTIVE', 'MONOGAE_MSDA_OPENMP': '1'}


def stage_omp_env(env, loader_workers, procs, user_env=None):
    """``env`` with the OpenMP settings of the training and evaluation stages.

    :data:`FAST_OMP_ENV` when the training stage has the cores to itself (one process,
    ``loader_workers == 0``) and the user set none of :data:`OMP_ENV_KEYS`
    (``user_env``: the variables the user set, default :data:`USER_OMP_ENV`); else
    ``env`` unchanged (the tools' passive waiting, or the user's own settings)."""
    user_env = USER_OMP_ENV if user_env is None else user_env
    env = dict(env)
    if not user_env and loader_workers == 0 and procs == 1:
        env.update(FAST_OMP_ENV)
    return env


def train_command(py, procs, args_after_script, threads=None):
    """``(cmd, env)`` of the training stage: ``tools/train.py`` itself for one process,
    else ``torchrun --standalone`` (one node, a free port) with ``procs`` processes and
    ``--launcher pytorch``,
    each with ``threads // procs`` OpenMP threads (``threads``: ``OMP_NUM_THREADS`` or
    the core count)."""
    env = dict(os.environ)
    if procs <= 1:
        return [py, 'tools/train.py'] + args_after_script, env
    if threads is None:
        threads = int(os.environ.get('OMP_NUM_THREADS', 0) or os.cpu_count() or 1)
    env['OMP_NUM_THREADS'] = str(max(1, threads // procs))
    cmd = [py, '-m', 'torch.distributed.run', '--standalone', f'--nproc_per_node={procs}',
           'tools/train.py']
    cmd += args_after_script[:1] + ['--launcher', 'pytorch'] + args_after_script[1:]
    return cmd, env


# seconds a stage has to end after the main job is stopped, before it is killed
STAGE_GRACE_S = 120


class Stages:
    """Runs the stages, shows progress, records wall times."""

    def __init__(self, total):
        self.total = total
        self.n = 0
        self.times = {}

    def run(self, name, cmd, env=None):
        self.n += 1
        print(f'\n===== [{self.n}/{self.total}] {name} =====', flush=True)
        print('$ ' + ' '.join(cmd), flush=True)
        t0 = time.time()
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
        try:
            proc.wait()
        except BaseException:
            # stopped (SIGTERM, Ctrl-C): the stage gets SIGTERM and STAGE_GRACE_S to end
            # (training: the running iteration and its checkpoint, tools/train.py), then
            # SIGKILL
            proc.terminate()
            try:
                proc.wait(timeout=STAGE_GRACE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise
        self.times[name] = round(time.time() - t0, 1)
        if proc.returncode != 0:
            raise SystemExit(f'[demo] stage "{name}" failed with exit code {proc.returncode}; '
                             'its output is above')
        print(f'----- {name}: {self.times[name]:.1f} s', flush=True)


def results_table(metrics, classes=('Car', 'Pedestrian', 'Cyclist')):
    """The paper-form table (class x Easy/Mod/Hard) of AP3D and APBEV at R40."""
    lines = []
    for kind in ('AP3D', 'APBEV', 'AP2D'):
        head = f'{kind + "|R40":<16}{"Easy":>8}{"Mod.":>8}{"Hard":>8}'
        lines.append(head)
        for cls in classes:
            keys = [k for k in metrics if f'{cls}/{kind}_R40_moderate@' in k]
            if not keys:
                continue
            for key in sorted(keys):
                iou = key.split('@')[-1]
                vals = [metrics.get(key.replace('moderate', d), float('nan'))
                        for d in ('easy', 'moderate', 'hard')]
                lines.append(f'{cls + " @" + iou:<16}' + ''.join(f'{v:8.2f}' for v in vals))
        lines.append('')
    return '\n'.join(lines)


def main(argv=None):
    args = parse_args(argv)
    v = dict(VARIANTS['quick' if args.quick else 'default'])
    for k in ('frames', 'val_frames', 'epochs'):
        if getattr(args, k) is not None:
            v[k] = getattr(args, k)
    if args.extra_frames < 0:
        raise SystemExit(f'[demo] --extra-frames {args.extra_frames}: must be >= 0')
    v['extra_frames'] = args.extra_frames
    wd = osp.abspath(args.work_dir)
    raw, data = osp.join(wd, 'raw'), osp.join(wd, 'data') + '/'
    train_dir, test_dir = osp.join(wd, 'train'), osp.join(wd, 'test')
    vis_dir = osp.join(wd, 'vis')
    os.makedirs(wd, exist_ok=True)
    py = sys.executable
    t_start = time.time()
    print(f'[demo] variant: {"quick" if args.quick else "default"} {v}; work dir {wd}')

    st = Stages(total=4)
    if args.data_from:
        raw, data = reuse_data(args.data_from, v, args.seed)
        print(f'[demo] stages 1-2 skipped: data of {args.data_from}')
    else:
        st.run('synthetic data', [py, 'tools/make_synthetic.py', '--format', 'dair-v2x-i',
                                  '--out', raw, '--frames', str(v['frames']),
                                  '--val-frames', str(v['val_frames']),
                                  '--extra-train-frames', str(v['extra_frames']),
                                  '--seed', str(args.seed), '--scale', str(v['scale']),
                                  '--workers', str(args.workers)])
        split = osp.join(raw, 'split.json')
        st.run('convert', [py, 'tools/create_data.py', 'dair-v2x-i', '--root', raw,
                           '--out', data, '--split-file', split,
                           '--workers', str(args.workers)])
    data_opts = data_root_options(data, eval_split=args.eval_split)
    e = v['epochs']
    # the effective settings, used for the run and recorded in summary.json
    # (a validation interval beyond the last epoch: no validation during training)
    v['val_interval'] = args.val_interval or v['val_interval'] or e + 1
    train_seed = args.seed if args.train_seed is None else args.train_seed
    from mmengine.config import Config
    cfg = Config.fromfile(args.config)
    loader_workers = args.loader_workers
    if loader_workers is None:
        loader_workers = cfg.train_dataloader.get('num_workers', 0)
    settings = dict(v, eval_split=args.eval_split, flip=not args.no_flip, lr=args.lr,
                    seed=args.seed, train_seed=train_seed, config=args.config,
                    loader_workers=loader_workers,
                    cfg_options=args.cfg_options)
    opts = data_opts + [f'train_cfg.max_epochs={e}',
                        f'train_cfg.val_interval={v["val_interval"]}',
                        ] + loader_options(args.loader_workers) + [
                        f'default_hooks.checkpoint.interval={e}',
                        # the last checkpoint is tested below (metrics + pictures): not
                        # validated a first time inside training
                        'train_cfg.val_at_end=False',
                        ] + schedule_options(cfg.param_scheduler, e) + args.cfg_options
    if args.no_flip:
        opts.append('train_dataloader.dataset.pipeline.3.flip_ratio=0.0')
    if args.lr is not None:
        opts.append(f'optim_wrapper.optimizer.lr={args.lr}')
    batch = cfg.train_dataloader.batch_size
    for o in args.cfg_options:  # a batch size given on the command line
        if o.startswith('train_dataloader.batch_size='):
            batch = int(o.split('=', 1)[1])
    procs = args.procs
    if procs < 1 or batch % procs:
        raise SystemExit(f'[demo] --procs {procs}: the batch of {batch} must split evenly '
                         'over the training processes')
    if procs > 1:  # the batch of the config is the total: each process takes its share
        opts.append(f'train_dataloader.batch_size={batch // procs}')
    settings['procs'] = procs
    # the OpenMP settings of the training and the evaluation stage (see stage_omp_env;
    # the evaluation is one process whose data loader's one worker mostly waits:
    # measured with the in-training validation, 0.088 s a frame with active waiting,
    # 0.11-0.12 s with passive waiting)
    settings['resume'] = bool(args.resume)
    cmd, train_env = train_command(py, procs, [args.config, '--work-dir', train_dir,
                                               '--seed', str(train_seed)] +
                                   (['--resume'] if args.resume else []) +
                                   ['--cfg-options'] + opts)
    train_env = stage_omp_env(train_env, loader_workers, procs)
    eval_env = stage_omp_env(os.environ, loader_workers=0, procs=1)
    settings['omp_env'] = {stage: {k: e.get(k) for k in OMP_ENV_KEYS}
                           for stage, e in (('train', train_env), ('evaluate', eval_env))}
    st.run('train', cmd, env=train_env)
    train_frames = v['frames'] + v['extra_frames']
    iters_per_epoch = -(-train_frames // batch)  # drop_last is off
    with open(osp.join(train_dir, 'last_checkpoint')) as f:
        ckpt = f.read().strip()
    metrics_json = osp.join(test_dir, 'metrics.json')
    # evaluate with the config the training run wrote (the model it trained, even if
    # the config file changed while it ran)
    run_cfg = osp.join(train_dir, osp.basename(args.config))
    if not osp.isfile(run_cfg):
        raise SystemExit(f'[demo] the training run wrote no config {run_cfg}')
    # the plain evaluation (metrics + pictures) and, in the same process (one start-up),
    # the flip test-time augmentation of the same checkpoint (monogae.models.tta); the
    # learning curve stays that of the plain evaluations
    tta_json = osp.join(test_dir + '_tta', 'metrics.json')
    tta_args = (['--also-tta', '--tta-work-dir', test_dir + '_tta',
                 '--tta-metrics-json', tta_json] if with_tta_stage(args) else [])
    st.run('evaluate', [py, 'tools/test.py', run_cfg, ckpt, '--work-dir', test_dir,
                        '--show-dir', vis_dir, '--metrics-json', metrics_json] + tta_args +
           ['--cfg-options'] + data_opts + args.cfg_options, env=eval_env)
    with open(metrics_json) as f:
        metrics = json.load(f)
    metrics_tta = None
    if with_tta_stage(args):
        with open(tta_json) as f:
            metrics_tta = json.load(f)
    curve = learning_curve(train_dir, iters_per_epoch, final=(e, metrics))
    curve_png = plot_learning_curve(
        curve, osp.join(wd, 'learning_curve.png'),
        title=f'synthetic {args.eval_split} split, '
              f'{train_frames} training frames, '
              f'seed {args.seed}' +
              (f', training seed {train_seed}' if train_seed != args.seed else ''))
    pictures = sorted(glob.glob(osp.join(vis_dir, '**', '*.png'), recursive=True))
    summary = dict(variant='quick' if args.quick else 'default', settings=settings,
                   metrics=metrics, metrics_tta=metrics_tta, learning_curve=curve,
                   stage_seconds=st.times,
                   total_seconds=round(time.time() - t_start, 1),
                   paths=dict(work_dir=wd, raw_data=raw, info_files=data,
                              checkpoint=ckpt, train_log_dir=train_dir,
                              test_dir=test_dir, pictures=vis_dir,
                              learning_curve=curve_png),
                   num_pictures=len(pictures))
    with open(osp.join(wd, 'summary.json'), 'w') as f:
        json.dump(summary, f, indent=2, default=float)
    print(f'\n===== results (synthetic {args.eval_split} split) =====')
    print(results_table({k.split('/', 1)[-1] if k.startswith('Roadside/') else k: val
                         for k, val in metrics.items()}))
    if metrics_tta is not None:
        print('\n----- the same checkpoint with flip test-time augmentation (--tta) -----')
        print(results_table({k.split('/', 1)[-1] if k.startswith('Roadside/') else k: val
                             for k, val in metrics_tta.items()}))
    if curve:
        print('Car AP3D / AP2D |R40 moderate during training: ' + ', '.join(
            f'iter {c["iteration"]} ({c["train_seconds"]:.0f} s): '
            f'{c.get("Car/AP3D_R40_moderate@0.50", float("nan")):.2f} / '
            f'{c.get("Car/AP2D_R40_moderate@0.50", float("nan")):.2f}'
            for c in curve))
    print('stage times (s): ' + ', '.join(f'{k} {t}' for k, t in st.times.items()) +
          f'; total {summary["total_seconds"]} s')
    print(f'checkpoint: {ckpt}\npictures:   {vis_dir} ({len(pictures)} PNG)\n'
          f'summary:    {osp.join(wd, "summary.json")}')
    return summary


def stop_stages_on_sigterm():
    """Make SIGTERM (``kill``, a job scheduler) end the running stage too: the signal
    becomes a ``SystemExit``, on which :meth:`Stages.run` passes SIGTERM on to the
    stage (the training stage then writes the checkpoint of its last iteration) and
    kills it after ``STAGE_GRACE_S`` (without this the stage would run on, orphaned)."""
    import signal

    def handler(signum, frame):
        raise SystemExit(f'[demo] stopped by signal {signum}')
    signal.signal(signal.SIGTERM, handler)


if __name__ == '__main__':
    stop_stages_on_sigterm()
    main()

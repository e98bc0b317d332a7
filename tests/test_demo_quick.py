"""The main job's --quick variant runs end to end (data -> convert -> train -> eval -> pictures)."""
import json
import os
import os.path as osp
import subprocess
import sys

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))


def test_demo_quick_end_to_end(tmp_path):
    wd = tmp_path / 'demo'
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get('OMP_NUM_THREADS', '2'))
    proc = subprocess.run([sys.executable, 'tools/demo.py', '--quick', '--work-dir', str(wd)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((wd / 'summary.json').read_text())
    # the flip test-time augmentation is evaluated in the evaluation's own process
    assert set(summary['stage_seconds']) == {'synthetic data', 'convert', 'train', 'evaluate'}
    # the metric's own keys, for every class and difficulty
    for cls in ('Car', 'Pedestrian', 'Cyclist'):
        for diff in ('easy', 'moderate', 'hard'):
            key = next(k for k in summary['metrics']
                       if k.endswith(f'{cls}/AP3D_R40_{diff}@' + k.split('@')[-1]))
            assert 0.0 <= summary['metrics'][key] <= 100.0
            # and the second evaluation, with flip test-time augmentation
            assert 0.0 <= summary['metrics_tta'][key] <= 100.0
    assert osp.isfile(summary['paths']['checkpoint'])
    pngs = [f for _, _, fs in os.walk(summary['paths']['pictures']) for f in fs
            if f.endswith('.png')]
    kinds = {f.rsplit('_', 1)[-1] for f in pngs}
    assert {'boxes.png', 'bev.png', 'ground.png', 'attention.png'} <= kinds, kinds
    assert 'AP3D|R40' in proc.stdout and 'summary' in proc.stdout
    assert 'results (synthetic val split)' in proc.stdout
    assert 'with flip test-time augmentation' in proc.stdout
    assert ' --also-tta ' in proc.stdout
    assert osp.isfile(wd / 'test_tta' / 'metrics.json')
    # evaluated with the config the training run wrote (the model it trained)
    assert f"tools/test.py {wd / 'train' / 'monogae_r18_synthetic.py'} " in proc.stdout
    assert summary['settings']['eval_split'] == 'val' and summary['settings']['epochs'] == 1
    assert summary['settings']['flip'] is True
    for stage in ('train', 'evaluate'):
        assert set(summary['settings']['omp_env'][stage]) == {'OMP_WAIT_POLICY',
                                                              'MONOGAE_MSDA_OPENMP'}
    # the learning curve: no validation during the quick run, the final evaluation only
    curve = summary['learning_curve']
    assert len(curve) == 1 and curve[0]['epoch'] == 1 and curve[0]['train_seconds'] > 0
    assert osp.isfile(summary['paths']['learning_curve'])
    _check_precise_bn_tool(wd, summary, env)


def _check_precise_bn_tool(wd, summary, env):
    """tools/precise_bn.py on the quick run's checkpoint: only BatchNorm statistics
    change, averaged over the training frames it could get (16 frames: 8 batches)."""
    import torch
    cfg = str(wd / 'train' / 'monogae_r18_synthetic.py')
    data = str(wd / 'data') + '/'
    out = wd / 'precise_bn.pth'
    proc = subprocess.run(
        [sys.executable, 'tools/precise_bn.py', cfg, summary['paths']['checkpoint'], str(out),
         '--cfg-options', f'train_dataloader.dataset.data_root={data}'],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert 'averaged over 8 batches of 2' in proc.stdout
    old = torch.load(summary['paths']['checkpoint'], map_location='cpu',
                     weights_only=False)['state_dict']
    new = torch.load(out, map_location='cpu', weights_only=False)['state_dict']
    assert old.keys() == new.keys()
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed and all(k.rsplit('.', 1)[-1] in
                           ('running_mean', 'running_var', 'num_batches_tracked')
                           for k in changed), sorted(changed)[:5]


def _demo_tool():
    """tools/demo.py as a module (its functions, without running the main job)."""
    from test_eval_metric import load_tool
    return load_tool('demo')


def test_learning_curve_from_scalars_and_plot(tmp_path):
    """AP against iterations and training seconds from mmengine's scalars.json."""
    demo = _demo_tool()
    log = tmp_path / 'train' / '20261216_000000' / 'vis_data'
    log.mkdir(parents=True)
    recs = [dict(iter=10, time=2.0, loss=5.0), dict(iter=20, time=1.0, loss=4.0),
            {'Roadside/Car/AP3D_R40_moderate@0.50': 1.5,
             'Roadside/Car/AP2D_R40_moderate@0.50': 9.0, 'step': 1},
            dict(iter=30, time=3.0, loss=3.0), dict(iter=40, time=3.0, loss=3.0),
            {'Roadside/Car/AP3D_R40_moderate@0.50': 4.0,
             'Roadside/Car/AP2D_R40_moderate@0.50': 20.0, 'step': 2}]
    (log / 'scalars.json').write_text('\n'.join(json.dumps(r) for r in recs) + '\n{bad\n')
    rows = demo.learning_curve(str(tmp_path / 'train'), iters_per_epoch=20)
    assert [r['iteration'] for r in rows] == [20, 40]
    # 10 x 2.0 + 10 x 1.0 = 30 s after epoch 1; + 20 x 3.0 = 90 s after epoch 2
    assert [r['train_seconds'] for r in rows] == [30.0, 90.0]
    assert rows[1]['Car/AP3D_R40_moderate@0.50'] == 4.0
    assert rows[1]['Car/AP2D_R40_moderate@0.50'] == 20.0
    png = demo.plot_learning_curve(rows, str(tmp_path / 'curve.png'))
    assert osp.getsize(png) > 1000
    assert demo.plot_learning_curve([], str(tmp_path / 'none.png')) is None
    # the final evaluation is appended unless that epoch was validated already
    final = {'Roadside/Car/AP3D_R40_moderate@0.50': 5.0, 'Roadside/Car/AP3D_R40_easy@0.50': 1}
    rows = demo.learning_curve(str(tmp_path / 'train'), 20, final=(3, final))
    assert rows[-1]['epoch'] == 3 and rows[-1]['Car/AP3D_R40_moderate@0.50'] == 5.0
    assert rows[-1]['train_seconds'] == 90.0 and 'Car/AP3D_R40_easy@0.50' not in rows[-1]
    assert len(demo.learning_curve(str(tmp_path / 'train'), 20, final=(2, final))) == 2


def test_learning_curve_forgets_an_earlier_run_in_the_same_work_dir(tmp_path):
    """``make demo`` twice in one work dir: the second run's curve only."""
    demo = _demo_tool()
    ap = 'Roadside/Car/AP3D_R40_moderate@0.50'
    old = [dict(iter=10, time=9.0), dict(iter=20, time=9.0), {ap: 50.0, 'step': 1},
           dict(iter=30, time=9.0)]
    new = [dict(iter=10, time=1.0), dict(iter=20, time=1.0), {ap: 2.0, 'step': 1},
           dict(iter=30, time=1.0), dict(iter=40, time=1.0), {ap: 3.0, 'step': 2}]
    for name, recs in (('20261216_000000', old), ('20261216_010000', new)):
        log = tmp_path / 'train' / name / 'vis_data'
        log.mkdir(parents=True)
        (log / 'scalars.json').write_text('\n'.join(json.dumps(r) for r in recs))
    rows = demo.learning_curve(str(tmp_path / 'train'), iters_per_epoch=20)
    assert [(r['epoch'], r['train_seconds'], r['Car/AP3D_R40_moderate@0.50'])
            for r in rows] == [(1, 20.0, 2.0), (2, 40.0, 3.0)]


def test_schedule_options_scale_each_scheduler_kind_to_the_run():
    demo = _demo_tool()
    warm = dict(type='LinearLR', start_factor=1.0, by_epoch=False, begin=0, end=30)
    ms = [dict(type='MultiStepLR', begin=0, end=60, milestones=[40, 52]), warm]
    assert demo.schedule_options(ms, 6) == ['param_scheduler.0.end=6',
                                            'param_scheduler.0.milestones=[5]']
    # the main job's 12 epochs decay after the 11th (docs/learning.md, rows D11)
    assert demo.schedule_options(ms, 12)[1] == 'param_scheduler.0.milestones=[11]'
    assert demo.schedule_options(ms, 60)[1] == 'param_scheduler.0.milestones=[54]'
    cos = [dict(type='CosineAnnealingLR', begin=0, end=60, T_max=60), warm]
    assert demo.schedule_options(cos, 20) == ['param_scheduler.0.end=20',
                                              'param_scheduler.0.T_max=20']
    assert demo.schedule_options(dict(type='LinearLR', end=60), 3) == ['param_scheduler.end=3']
    import pytest
    with pytest.raises(SystemExit, match='PolyLR'):
        demo.schedule_options([dict(type='PolyLR')], 6)
    # the cosine A/B config's scheduler is one the demo can scale
    from mmengine.config import Config
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'experiments',
                                   'r18_synthetic_cosine.py'))
    assert demo.schedule_options(cfg.param_scheduler, 6)[1] == 'param_scheduler.0.T_max=6'
    # a cooldown (a LinearLR that begins later) keeps its fraction of the run
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'experiments',
                                   'r18_synthetic_cooldown.py'))
    assert demo.schedule_options(cfg.param_scheduler, 12) == [
        'param_scheduler.0.end=12', 'param_scheduler.0.begin=7.2']
    assert demo.schedule_options(cfg.param_scheduler, 150)[1] == 'param_scheduler.0.begin=90'
    # ... and, built by mmengine for the main job (12 epochs of 200 iterations), keeps
    # the learning rate until iteration 1440, then lowers it linearly to 1 % at the end
    import torch
    from mmengine.registry import PARAM_SCHEDULERS
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = PARAM_SCHEDULERS.build(dict(cfg.param_scheduler[0], begin=7.2, end=12,
                                        epoch_length=200), default_args=dict(optimizer=opt))
    lrs = []
    for _ in range(2400):
        lrs.append(opt.param_groups[0]['lr'])
        opt.step()
        sched.step()
    assert lrs[1440] == 1.0 and lrs[1441] < 1.0
    # (mmengine's LinearLR reaches its end factor at the run's last iteration)
    assert abs(lrs[1920] - (1 - 0.99 * 480 / 959)) < 1e-6
    assert abs(lrs[-1] - 0.01) < 1e-6


def test_data_from_reuses_matching_data_and_refuses_other_settings(tmp_path):
    import pytest
    demo = _demo_tool()
    variant = dict(frames=400, val_frames=100, scale=0.25)
    src = tmp_path / 'earlier'
    with pytest.raises(SystemExit, match='dair_v2x_i_infos_train.pkl is missing'):
        demo.reuse_data(str(src), variant, 0)
    (src / 'data').mkdir(parents=True)
    for split in ('train', 'val'):
        (src / 'data' / f'dair_v2x_i_infos_{split}.pkl').write_bytes(b'')
    raw, data = demo.reuse_data(str(src), variant, 0)
    assert raw == str(src / 'raw') and data == str(src / 'data') + '/'
    (src / 'summary.json').write_text(json.dumps(dict(settings=dict(
        frames=400, val_frames=100, scale=0.25, seed=1))))
    with pytest.raises(SystemExit, match='seed=1'):
        demo.reuse_data(str(src), variant, 0)
    # data with further training frames (--extra-frames) are other data; a summary from
    # before the option has none
    (src / 'summary.json').write_text(json.dumps(dict(settings=dict(
        frames=400, val_frames=100, scale=0.25, seed=0, extra_frames=2400))))
    with pytest.raises(SystemExit, match='extra_frames=2400'):
        demo.reuse_data(str(src), variant, 0)
    demo.reuse_data(str(src), dict(variant, extra_frames=2400), 0)
    (src / 'summary.json').write_text(json.dumps(dict(settings=dict(
        frames=400, val_frames=100, scale=0.25, seed=0))))
    demo.reuse_data(str(src), dict(variant, extra_frames=0), 0)
    with pytest.raises(SystemExit, match='extra_frames=0'):
        demo.reuse_data(str(src), dict(variant, extra_frames=8), 0)
    (src / 'summary.json').write_text('{not json')
    with pytest.raises(SystemExit, match='not valid JSON'):
        demo.reuse_data(str(src), variant, 0)


class _Stop(Exception):
    pass


def _intercepted_demo(tmp_path, monkeypatch):
    """(demo module, earlier work dir with empty info files, list of the stages'
    ``(name, cmd, env)``): the first stage run raises ``_Stop``."""
    demo = _demo_tool()
    src = tmp_path / 'earlier'
    (src / 'data').mkdir(parents=True)
    for split in ('train', 'val'):
        (src / 'data' / f'dair_v2x_i_infos_{split}.pkl').write_bytes(b'')
    calls = []

    def run(self, name, cmd, env=None):
        calls.append((name, cmd, env))
        raise _Stop

    monkeypatch.setattr(demo.Stages, 'run', run)
    return demo, src, calls


def test_train_seed_changes_the_training_seed_only(tmp_path, monkeypatch):
    """--train-seed: a second training run on the data of --seed (the spread of a row)."""
    import pytest
    demo, src, calls = _intercepted_demo(tmp_path, monkeypatch)
    for extra, want in (([], '0'), (['--train-seed', '3'], '3')):
        calls.clear()
        with pytest.raises(_Stop):
            demo.main(['--work-dir', str(tmp_path / 'wd'), '--data-from', str(src)] + extra)
        (name, cmd, _), = calls
        assert name == 'train'
        assert cmd[cmd.index('--seed') + 1] == want


def test_resume_continues_the_training_stage(tmp_path, monkeypatch):
    """--resume: tools/train.py --resume (the newest checkpoint of WORK_DIR/train),
    before the config overrides; not passed by default."""
    import pytest
    demo, src, calls = _intercepted_demo(tmp_path, monkeypatch)
    base = ['--work-dir', str(tmp_path / 'wd'), '--data-from', str(src)]
    for extra, want in (([], False), (['--resume'], True)):
        calls.clear()
        with pytest.raises(_Stop):
            demo.main(base + extra)
        (name, cmd, _), = calls
        assert name == 'train'
        assert ('--resume' in cmd) is want
        if want:
            assert cmd.index('--resume') < cmd.index('--cfg-options')
            assert cmd[cmd.index('--work-dir') + 1] == str(tmp_path / 'wd' / 'train')


def test_loader_workers_of_the_training_stage(tmp_path, monkeypatch):
    """--loader-workers: the training data loader's worker processes (default: the
    config's, 0 for the main job's, no option passed; with 0 no persistent workers, with
    more persistent ones, which keep their sample caches); --workers stays the data
    stages' option; negative is refused."""
    import pytest
    demo, src, calls = _intercepted_demo(tmp_path, monkeypatch)
    base = ['--work-dir', str(tmp_path / 'wd'), '--data-from', str(src)]
    for extra, want in (([], (None, None)), (['--loader-workers', '0'], ('0', 'False')),
                        (['--loader-workers', '2'], ('2', 'True')),
                        (['--workers', '3'], (None, None))):
        calls.clear()
        with pytest.raises(_Stop):
            demo.main(base + extra)
        (name, cmd, _), = calls
        assert name == 'train'
        workers = [o for o in cmd if o.startswith('train_dataloader.num_workers=')]
        assert workers == ([] if want[0] is None else
                           [f'train_dataloader.num_workers={want[0]}'])
        persistent = [o for o in cmd if o.startswith('train_dataloader.persistent_workers=')]
        assert persistent == ([] if want[1] is None else
                              [f'train_dataloader.persistent_workers={want[1]}'])
    with pytest.raises(SystemExit, match='loader-workers'):
        demo.main(base + ['--loader-workers', '-1'])


def test_procs_split_the_batch_and_launch_torchrun(tmp_path, monkeypatch):
    """--procs N: torchrun with N processes, the config's batch split over them, the
    threads too; --procs 1 runs tools/train.py itself; a batch that does not split
    evenly is refused."""
    import pytest
    demo, src, calls = _intercepted_demo(tmp_path, monkeypatch)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    base = ['--work-dir', str(tmp_path / 'wd'), '--data-from', str(src)]
    with pytest.raises(_Stop):
        demo.main(base + ['--procs', '2'])
    (name, cmd, env), = calls
    assert name == 'train'
    assert cmd[1:3] == ['-m', 'torch.distributed.run'] and '--nproc_per_node=2' in cmd
    assert cmd[cmd.index('tools/train.py') + 2:][:2] == ['--launcher', 'pytorch']
    # the config's batch of 2: one frame per process, one thread each
    assert cmd[-1] == 'train_dataloader.batch_size=1' or \
        'train_dataloader.batch_size=1' in cmd
    assert env['OMP_NUM_THREADS'] == '1'
    calls.clear()
    with pytest.raises(_Stop):
        demo.main(base + ['--procs', '1'])
    (_, cmd, _), = calls
    assert cmd[1] == 'tools/train.py' and '--launcher' not in cmd
    assert not any(o.startswith('train_dataloader.batch_size=') for o in cmd)
    with pytest.raises(SystemExit, match='split evenly'):
        demo.main(base + ['--procs', '3'])


def test_synthetic_configs_input_sizes():
    """The small config trains and tests at 320x192 (its experiment variants too); the
    480x288 variant sets both pipelines back; nothing else of the pipelines changes."""
    from mmengine.config import Config

    def sizes(path):
        cfg = Config.fromfile(osp.join(ROOT, 'configs', *path))
        return cfg, {k: [s['scale'] for s in cfg[k].dataset.pipeline
                         if s['type'] == 'ResizeMono3D']
                     for k in ('train_dataloader', 'val_dataloader', 'test_dataloader')}
    small, got = sizes(['monogae_r18_synthetic.py'])
    assert got == {k: [(320, 192)] for k in got}
    assert small.train_dataloader.batch_size == 2
    big, got = sizes(['experiments', 'r18_synthetic_480x288.py'])
    assert got == {k: [(480, 288)] for k in got}
    for key in ('train_dataloader', 'test_dataloader'):
        a, b = small[key].dataset.pipeline, big[key].dataset.pipeline
        assert [s['type'] for s in a] == [s['type'] for s in b]
    prior, got = sizes(['experiments', 'r18_synthetic_camera_prior.py'])
    assert got == {k: [(320, 192)] for k in got}
    assert [s['type'] for s in prior.test_dataloader.dataset.pipeline][-2:] == [
        'GenerateCameraGroundPrior', 'PackMonoGAEInputs']


def test_small_config_generates_the_camera_ground_prior_once():
    """The small config's camera ground prior (and its depth candidates on it): one
    prior step after the augmentations in every pipeline, and in the variants built on
    it; the calibrated-plane variant has none."""
    from mmengine.config import Config

    def load(*path):
        return Config.fromfile(osp.join(ROOT, 'configs', *path))

    for path in (['monogae_r18_synthetic.py'], ['experiments', 'r18_synthetic_480x288.py'],
                 ['experiments', 'r18_synthetic_camera_prior.py'],
                 ['monogae_r50_two_stage_camera_prior.py']):
        cfg = load(*path)
        assert cfg.model.ground_prior == 'camera_map', path
        for key in ('train_dataloader', 'val_dataloader', 'test_dataloader'):
            types = [s['type'] for s in cfg[key].dataset.pipeline]
            assert types.count('GenerateCameraGroundPrior') == 1, (path, key, types)
            assert types[-2:] == ['GenerateCameraGroundPrior', 'PackMonoGAEInputs']
            assert cfg[key].dataset.camera_ground_points == \
                'dair_v2x_i_camera_ground_points.pkl'
    assert load('monogae_r18_synthetic.py').model.ground_depth_map == 'prior'
    assert load('experiments', 'r18_synthetic_camera_prior.py').model.ground_depth_map == \
        'pred'
    old = load('experiments', 'r18_synthetic_denorm_prior.py')
    assert old.model.ground_prior == 'denorm' and old.model.ground_depth_map == 'pred'
    for key in ('train_dataloader', 'test_dataloader'):
        types = [s['type'] for s in old[key].dataset.pipeline]
        assert 'GenerateCameraGroundPrior' not in types
        assert old[key].dataset.camera_ground_points is None
    assert 'refined_cells_only' not in old.train_dataloader.dataset.pipeline[4]


def test_paper_recipe_of_the_readme_builds_on_the_small_config():
    """The README's paper recipe on the small config (learnable queries, no ground
    prior, the stride-8 neck levels) builds and has what it says."""
    from mmengine.config import Config

    import monogae  # noqa: F401
    from mmdet3d.registry import MODELS
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'experiments',
                                   'r18_synthetic_denorm_prior.py'))
    cfg.merge_from_dict({
        'model.proposal_head': None, 'model.ground_prior': None,
        'model.ground_depth_map': 'pred', 'model.decoder_fine_level': False,
        'model.fine_feature_index': None, 'model.backbone.out_indices': (1, 2, 3),
        'model.bbox_head.loss_angle.loss_weight': 1.0,
        'model.bbox_head.loss_dim.loss_weight': 1.0,
        'model.bbox_head.refine_proposals': False, 'model.bbox_head.with_keypoints': False,
        'train_dataloader.batch_size': 8})
    model = MODELS.build(cfg.model)
    assert model.proposal_head is None and model.ground_prior is None
    assert model.query_embedding.num_embeddings == cfg.model.num_queries
    assert 'GenerateCameraGroundPrior' not in [
        s['type'] for s in cfg.train_dataloader.dataset.pipeline]


def test_tta_stage_is_skipped_without_tta_or_flip():
    """The second evaluation (flip TTA) runs by default, not with --no-tta, and not for
    a model trained with --no-flip (it never saw mirror images)."""
    demo = _demo_tool()
    assert demo.with_tta_stage(demo.parse_args([]))
    assert not demo.with_tta_stage(demo.parse_args(['--no-tta']))
    assert not demo.with_tta_stage(demo.parse_args(['--no-flip']))


def test_sigterm_stops_the_running_stage(tmp_path):
    """``kill`` of the main job ends its running stage too (no orphaned training); the
    stage gets SIGTERM first (the training stage then saves its last iteration)."""
    import signal
    import time
    pid_file = tmp_path / 'child.pid'
    term_file = tmp_path / 'child.term'
    script = (
        'import importlib.util, sys\n'
        f'spec = importlib.util.spec_from_file_location("d", {osp.join(ROOT, "tools", "demo.py")!r})\n'
        'd = importlib.util.module_from_spec(spec); spec.loader.exec_module(d)\n'
        'd.stop_stages_on_sigterm()\n'
        'child = ("import os, signal, sys, time\\n'
        'def h(s, f):\\n    open(%r, \'w\').write(\'term\'); sys.exit(3)\\n'
        'signal.signal(signal.SIGTERM, h)\\n'
        'open(%r, \'w\').write(str(os.getpid())); '
        f'time.sleep(120)" % ({str(term_file)!r}, {str(pid_file)!r}))\n'
        'd.Stages(1).run("sleep", [sys.executable, "-c", child])\n')
    proc = subprocess.Popen([sys.executable, '-c', script], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not pid_file.exists() or not pid_file.read_text():
        assert time.time() - t0 < 60 and proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    child = int(pid_file.read_text())
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode != 0 and 'stopped by signal' in err
    assert term_file.read_text() == 'term'  # SIGTERM reached the stage
    time.sleep(0.5)
    try:  # the child is gone (or a zombie about to be reaped)
        os.kill(child, 0)
        with open(f'/proc/{child}/status') as f:
            assert 'zombie' in f.read().lower()
    except (ProcessLookupError, FileNotFoundError):
        pass


def test_augmentation_experiment_configs():
    """The progressive-resizing and random-shift variants differ from the small config
    in their training input only; validation and test pipelines are its own."""
    from mmengine.config import Config

    def load(*path):
        return Config.fromfile(osp.join(ROOT, 'configs', *path))

    base = load('monogae_r18_synthetic.py')
    prog = load('experiments', 'r18_synthetic_progressive.py')
    hooks = [h for h in prog.custom_hooks if h['type'] == 'ProgressiveResizeHook']
    assert len(hooks) == 1 and hooks[0]['scales'][-1] == tuple(base.input_size)
    assert hooks[0]['switch_at'] == [0.0, 0.5]
    shift = load('experiments', 'r18_synthetic_shift.py')
    types = [s['type'] for s in shift.train_dataloader.dataset.pipeline]
    base_types = [s['type'] for s in base.train_dataloader.dataset.pipeline]
    assert types == base_types[:3] + ['RandomShiftMono3D'] + base_types[3:]
    for cfg in (prog, shift):
        for key in ('val_dataloader', 'test_dataloader'):
            assert cfg[key].dataset.pipeline == base[key].dataset.pipeline
        assert cfg.model == base.model


def test_precise_bn_experiment_config_builds_its_hook():
    """The precise-BN variant is the small config plus a PreciseBNHook that the registry
    builds; model and pipelines are the small config's."""
    from mmdet3d.registry import HOOKS
    from mmengine.config import Config

    import monogae  # noqa: F401
    base = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py'))
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'experiments',
                                   'r18_synthetic_precise_bn.py'))
    assert cfg.model == base.model
    assert cfg.train_dataloader.dataset.pipeline == base.train_dataloader.dataset.pipeline
    hooks = [HOOKS.build(h) for h in cfg.custom_hooks]
    assert [type(h).__name__ for h in hooks] == ['PreciseBNHook']
    assert hooks[0].num_samples == 200 and hooks[0].interval is None


def test_main_job_config_has_one_predictor_block_and_the_base_two():
    """The main job's small config predicts the plane map with one residual block (a
    speed lever, docs/learning.md rows GP1); the small base keeps the paper's two."""
    from mmengine.config import Config

    import monogae  # noqa: F401
    from mmdet3d.registry import MODELS
    main = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py'))
    base = Config.fromfile(osp.join(ROOT, 'configs', '_base_', 'models',
                                    'monogae_r18_small.py'))
    assert len(MODELS.build(main.model).ground_module.predictor) == 1
    assert len(MODELS.build(base.model).ground_module.predictor) == 2


def test_freeze_bn_experiment_config_builds_its_hook():
    """The frozen-BatchNorm variant is the small config plus a FreezeBNHook from the
    epoch of the main job's learning-rate decay (11, 0-based, of 12)."""
    from mmdet3d.registry import HOOKS
    from mmengine.config import Config

    import monogae  # noqa: F401
    base = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py'))
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'experiments',
                                   'r18_synthetic_freeze_bn.py'))
    assert cfg.model == base.model
    hooks = [HOOKS.build(h) for h in cfg.custom_hooks]
    assert [type(h).__name__ for h in hooks] == ['FreezeBNHook']
    assert hooks[0].begin_epoch == 11 and hooks[0].num_samples == 400


def test_main_job_config_weighs_the_projected_centre_x30():
    """The main job's small config weighs the projected centre's L1 by 150 (the paper
    config: 5), which both heads use (the dense head takes the decoder head's losses);
    built, the head holds that weight."""
    from mmengine.config import Config

    import monogae  # noqa: F401
    from mmdet3d.registry import MODELS
    main = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py'))
    paper = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r50.py'))
    assert paper.model.bbox_head.loss_center.loss_weight == 5.0
    head = MODELS.build(main.model).bbox_head
    assert head.loss_center.loss_weight == 150.0


def test_training_and_evaluation_stages_wait_actively_unless_told_otherwise():
    """The main job's training and evaluation stages run torch's OpenMP threads with
    active waiting and the deformable-attention kernel on torch's team (the same
    results, faster steps on a 2-core host), but only when the training process has the
    cores to itself and the user set neither variable."""
    demo = _demo_tool()
    base = {'OMP_WAIT_POLICY': 'PASSIVE', 'PATH': '/bin'}
    env = demo.stage_omp_env(base, loader_workers=0, procs=1, user_env={})
    assert env['OMP_WAIT_POLICY'] == 'ACTIVE' and env['MONOGAE_MSDA_OPENMP'] == '1'
    assert env['PATH'] == '/bin' and base['OMP_WAIT_POLICY'] == 'PASSIVE'  # a copy
    # loader workers or several training processes share the cores: passive waiting
    for kw in (dict(loader_workers=2, procs=1), dict(loader_workers=0, procs=2)):
        assert demo.stage_omp_env(base, user_env={}, **kw) == base
    # the user's own setting wins
    user = {'OMP_WAIT_POLICY': 'PASSIVE'}
    assert demo.stage_omp_env(base, 0, 1, user_env=user) == base
    assert demo.stage_omp_env(base, 0, 1, user_env={'MONOGAE_MSDA_OPENMP': '0'}) == base

"""tools/benchmark.py helpers and the MSDA side-by-side benchmark (small shapes)."""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from monogae.ops import FastMultiScaleDeformableAttention
from monogae.ops.benchmark import benchmark_msda, encoder_level_shapes, make_msda_inputs

ROOT = Path(__file__).resolve().parents[1]


def _load_tool(name):
    spec = importlib.util.spec_from_file_location(f'_tool_{name}', ROOT / 'tools' / f'{name}.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope='module')
def tool():
    return _load_tool('benchmark')


def test_encoder_level_shapes_real_input():
    shapes = encoder_level_shapes((512, 928))
    assert shapes == [(64, 116), (32, 58), (16, 29), (8, 15)]
    assert sum(h * w for h, w in shapes) == 9864


def test_make_msda_inputs_are_encoder_like():
    inp = make_msda_inputs([(8, 12), (4, 6)], batch=1, embed_dims=32, num_heads=4,
                           num_points=2)
    loc = inp['sampling_locations']
    assert loc.shape == (1, 8 * 12 + 4 * 6, 4, 2, 2, 2)
    assert inp['value'].shape == (1, 120, 4, 8)
    # attention weights sum to 1 over levels x points; most samples inside the maps
    assert torch.allclose(inp['attention_weights'].sum((-1, -2)), torch.ones(1, 120, 4))
    inside = ((loc >= 0) & (loc <= 1)).all(-1).float().mean()
    assert 0.5 < float(inside) < 1.0


def test_benchmark_msda_small_reports_both_and_matches(tmp_path):
    rep = benchmark_msda(img_hw=(64, 96), embed_dims=32, num_heads=4, num_points=2,
                         repeats=1, warmup=0, backends=('ext', 'torch'), log=None)
    assert set(rep['impls']) == {'mmcv', 'ext', 'torch'}
    for name in ('ext', 'torch'):
        cmp32 = rep['impls'][name]['vs_mmcv_float32']
        assert set(cmp32) == {'out', 'grad_value', 'grad_sampling_locations',
                              'grad_attention_weights'}
        for v in cmp32.values():
            assert v['max_abs_diff'] <= 1e-5 * max(1.0, v['ref_max_abs'])
        for v in rep['impls'][name]['vs_mmcv_float64'].values():
            assert v['max_abs_diff'] < 1e-10
    assert rep['msda_speedup'] > 0 and rep['msda_max_abs_diff'] < 1e-3
    json.dumps(rep)  # serialisable


def test_stage_timer_wraps_and_restores(tool):
    class M(nn.Module):
        def __init__(self):
            super().__init__()
            self.a = nn.Linear(3, 3)

        def step(self, x):
            return self.a(x) * 2

    m = M()
    orig_forward = m.a.forward
    timer = tool.StageTimer(dict(lin=(m.a, 'forward'), step=(m, 'step'),
                                 missing=(None, 'forward')), torch.device('cpu'))
    timer.enabled = True
    out = m.step(torch.ones(1, 3))
    got = timer.take()
    assert set(got) == {'lin', 'step'} and got['step'] >= got['lin'] > 0
    assert out.shape == (1, 3)
    timer.restore()
    assert 'step' not in vars(m) and 'forward' not in vars(m.a)
    assert m.a.forward == orig_forward


def test_drop_pretrained_removes_only_pretrained(tool):
    cfg = dict(backbone=dict(init_cfg=dict(type='Pretrained', checkpoint='x')),
               neck=dict(init_cfg=dict(type='Xavier')),
               head=[dict(init_cfg=[dict(type='Pretrained', checkpoint='y')])])
    tool._drop_pretrained(cfg)
    assert cfg['backbone']['init_cfg'] is None
    assert cfg['neck']['init_cfg'] == dict(type='Xavier')
    assert cfg['head'][0]['init_cfg'] is None


def test_matmul_peak_is_plausible(tool):
    peak = tool.measure_matmul_peak(torch.device('cpu'), n=256, repeats=2)
    assert 0.1 < peak < 1e5


def test_peak_memory_sees_an_allocation():
    # in a fresh process: in this one, what earlier tests left resident (or a reset
    # that falls back to the lifetime peak) decides whether 64 MiB show
    code = (
        'import sys, torch\n'
        f'sys.path.insert(0, {repr(str(ROOT / "tools"))})\n'
        'import benchmark as b\n'
        "mem = b.PeakMemory(torch.device('cpu'))\n"
        'mem.reset()\n'
        'base = mem.peak_mb()\n'
        'x = torch.ones(64 * 2**20 // 4)  # 64 MiB, touched\n'
        'x += 1\n'
        'print(mem.method, mem.peak_mb() - base)\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    method, grown = out.stdout.split()[-2:]
    assert float(grown) > 40, out.stdout


def test_msda_flops_counted_analytically(tool):
    m = FastMultiScaleDeformableAttention(embed_dims=32, num_heads=4, num_levels=2,
                                          num_points=3, batch_first=True)
    shapes = torch.tensor([[4, 5], [2, 3]])
    start = torch.tensor([0, 20])
    q = torch.randn(2, 7, 32)
    v = torch.randn(2, 26, 32)
    ref = torch.rand(2, 7, 2, 2)
    counter = [0]
    with tool._count_msda_flops(counter):
        m(q, value=v, reference_points=ref, spatial_shapes=shapes, level_start_index=start)
    assert counter[0] == 10 * 2 * 7 * 4 * 2 * 3 * 8


def test_pipeline_without_dataset_is_reported(tool):
    from mmengine.config import Config
    fps, err = tool.pipeline_throughput(Config(dict(model=dict())), 3)
    assert fps is None and 'train_dataloader' in err
    fps, err = tool.pipeline_throughput(Config(dict(train_dataloader=dict(
        dataset=dict(type='NoSuchDatasetType')))), 3)
    assert fps is None and 'could not build' in err


def test_missing_config_is_a_clear_error(tool, tmp_path):
    with pytest.raises(FileNotFoundError, match='config not found'):
        tool.load_config(str(tmp_path / 'nope.py'))


@pytest.mark.slow
def test_benchmark_tool_end_to_end_small(tmp_path):
    """Whole tool on the small model at a tiny input (about a minute on 2 cores)."""
    cfg = tmp_path / 'cfg.py'
    base = ROOT / 'configs' / '_base_'
    cfg.write_text(f"_base_ = ['{base / 'models' / 'monogae_r18_small.py'}', "
                   f"'{base / 'default_runtime.py'}']\n")
    out = tmp_path / 'bench.json'
    res = subprocess.run([sys.executable, str(ROOT / 'tools' / 'benchmark.py'), str(cfg),
                          '--shape', '64', '96', '--batch', '1', '--warmup', '0',
                          '--repeats', '1', '--train-repeats', '1', '--msda-repeats', '1',
                          '--json', str(out)], capture_output=True, text=True,
                         timeout=600, env={**os.environ, 'OMP_NUM_THREADS': '2'})
    assert res.returncode == 0, res.stderr[-3000:]
    rep = json.loads(out.read_text())
    for key in ('latency_ms', 'train_step_ms', 'gflops', 'matmul_peak_gflops',
                'flop_utilization', 'peak_mem_mb', 'pipeline_fps', 'msda_speedup',
                'msda_max_abs_diff'):
        assert key in rep, key
    assert rep['latency_ms'] > 0 and rep['train_step_ms'] > 0 and rep['gflops'] > 0
    assert 0 < rep['flop_utilization'] < 1.5
    assert {'backbone', 'neck', 'encoder', 'decoder', 'ground'} <= set(rep['stages_ms'])
    assert rep['pipeline_fps'] is None and rep['pipeline_error']


def test_benchmark_procs_reports_single_and_ddp_steps(tmp_path):
    """tools/benchmark_procs.py: one process against two DDP processes on fake frames of
    the small config, both step times and the speed-up in its JSON."""
    out = tmp_path / 'procs.json'
    proc = subprocess.run(
        [sys.executable, str(ROOT / 'tools' / 'benchmark_procs.py'), '--shape', '32',
         '64', '--repeats', '1', '--warmup', '0', '--threads', '2', '--json', str(out)],
        capture_output=True, text=True, timeout=300,
        env=dict(os.environ, OMP_NUM_THREADS='1'))
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res['procs'] == 2 and res['batch'] == 2 and res['matmul_peak_gflops'] > 0
    assert res['single_step_ms'] > 0 and res['ddp_step_ms'] > 0
    assert res['speedup'] == pytest.approx(res['single_step_ms'] / res['ddp_step_ms'],
                                           rel=0.01)
    assert 'speed-up of ddp' in proc.stdout


def test_benchmark_variants_times_each_variant(tmp_path):
    """tools/benchmark_variants.py: two variants of the small config, interleaved."""
    import importlib.util
    import json
    spec = importlib.util.spec_from_file_location(
        'benchmark_variants', str(ROOT / 'tools' / 'benchmark_variants.py'))
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    out = tmp_path / 'v.json'
    res = tool.main([str(ROOT / 'configs' / 'monogae_r18_synthetic.py'),
                     '--variant', 'default', '--variant', 'q10', 'model.num_queries=10',
                     '--shape', '64', '128', '--objects', '2', '--warmup', '0',
                     '--repeats', '2', '--json', str(out)])
    saved = json.loads(out.read_text())
    assert [v['name'] for v in saved['variants']] == ['default', 'q10']
    assert saved['variants'][1]['options'] == ['model.num_queries=10']
    assert saved['variants'][0]['ratio'] == 1.0
    assert all(len(v['train_step_ms_all']) == 2 and v['train_step_ms'] > 0
               for v in saved['variants'])
    assert saved['matmul_peak_gflops'] > 0 and res['threads'] >= 1


def test_benchmark_threads_settings():
    """tools/benchmark_threads.py: each setting becomes the environment of its worker
    process; a malformed one is refused with its text."""
    bt = _load_tool('benchmark_threads')
    assert bt.parse_setting('2:active:omp') == (2, 'ACTIVE', 'omp')
    env = bt.setting_env('1:PASSIVE:pool', base={'PATH': '/bin'})
    assert env == {'PATH': '/bin', 'OMP_NUM_THREADS': '1', 'OMP_WAIT_POLICY': 'PASSIVE',
                   'MONOGAE_MSDA_OPENMP': '0'}
    assert bt.setting_env('2:ACTIVE:omp', base={})['MONOGAE_MSDA_OPENMP'] == '1'
    for bad in ('2:ACTIVE', '0:PASSIVE:pool', 'x:PASSIVE:pool', '2:SPIN:pool', '2:ACTIVE:tbb'):
        with pytest.raises(ValueError, match=bad):
            bt.parse_setting(bad)


# ------------------- tools/benchmark.py: the rewritten model against the model as built
class _Fixed(torch.nn.Module):
    """A 'model' whose tensor-mode outputs are given."""

    def __init__(self, outs):
        super().__init__()
        self.outs = outs

    def data_preprocessor(self, data, training):
        return {}

    def forward(self, mode='tensor'):
        return self.outs


def _outs(seed=0):
    g = torch.Generator().manual_seed(seed)
    L, B, Q = 2, 2, 6
    return dict(center=torch.rand(L, B, Q, 2, generator=g),
                cls=torch.randn(L, B, Q, 3, generator=g),
                depth=torch.rand(L, B, Q, generator=g) * 50,
                ground_map=torch.randn(2, 4, 3, 5, generator=g))


def test_reordered_queries_are_paired_and_a_real_difference_is_reported():
    diff = _load_tool('benchmark').raw_output_diff
    a = _outs()
    perm = torch.tensor([3, 0, 5, 1, 2, 4])
    b = {k: (v[:, :, perm] if k != 'ground_map' else v.clone()) for k, v in a.items()}
    assert diff(_Fixed(a), _Fixed(b), None) == (0.0, 0)
    # a query selected at another cell is left out and counted
    c = {k: v.clone() for k, v in b.items()}
    c['center'][0, 1, 2] += 0.5
    c['depth'][0, 1, 2] += 100.0
    assert diff(_Fixed(a), _Fixed(c), None) == (0.0, 1)
    # a changed output of a paired query, and of the dense ground map, are reported
    d = {k: v.clone() for k, v in b.items()}
    d['depth'][1, 0, 4] += 0.25
    got, n = diff(_Fixed(a), _Fixed(d), None)
    assert n == 0 and abs(got - 0.25) < 1e-5
    e = {k: v.clone() for k, v in b.items()}
    e['ground_map'][1, 2, 0, 3] -= 0.125
    got, n = diff(_Fixed(a), _Fixed(e), None)
    assert n == 0 and abs(got - 0.125) < 1e-6

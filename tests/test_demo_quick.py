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
    assert set(summary['stage_seconds']) == {'synthetic data', 'convert', 'train', 'evaluate'}
    # the metric's own keys, for every class and difficulty
    for cls in ('Car', 'Pedestrian', 'Cyclist'):
        for diff in ('easy', 'moderate', 'hard'):
            key = next(k for k in summary['metrics']
                       if k.endswith(f'{cls}/AP3D_R40_{diff}@' + k.split('@')[-1]))
            assert 0.0 <= summary['metrics'][key] <= 100.0
    assert osp.isfile(summary['paths']['checkpoint'])
    pngs = [f for _, _, fs in os.walk(summary['paths']['pictures']) for f in fs
            if f.endswith('.png')]
    kinds = {f.rsplit('_', 1)[-1] for f in pngs}
    assert {'boxes.png', 'bev.png', 'ground.png', 'attention.png'} <= kinds, kinds
    assert 'AP3D|R40' in proc.stdout and 'summary' in proc.stdout
    assert 'results (synthetic val split)' in proc.stdout
    assert summary['settings']['eval_split'] == 'val' and summary['settings']['epochs'] == 1
    assert summary['settings']['flip'] is True

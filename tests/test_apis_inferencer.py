"""Inference for users: arrays, files, clear errors."""
import json
import os.path as osp
import subprocess
import sys

import numpy as np
import pytest
import torch
from mmengine.config import Config

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
CALIB = 'P2: 540.0 0.0 240.0 0.0 0.0 540.0 135.0 0.0 0.0 0.0 1.0 0.0\n'
DENORM = '-0.0109 -0.9771 -0.2124 7.0044\n'


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    """A tiny config and a checkpoint of its randomly initialised model."""
    import monogae  # noqa: F401
    from mmdet3d.registry import MODELS
    from mmengine.runner import save_checkpoint
    d = tmp_path_factory.mktemp('inf')
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py'))
    for step in cfg.test_dataloader.dataset.pipeline:
        if step['type'] == 'ResizeMono3D':
            step['scale'] = (192, 96)
    cfg.model.test_cfg.score_thr = 0.0
    # the fp32 / bf16 comparison below counts predictions: the NMS of an untrained
    # model's near-identical boxes depends on bf16 rounding
    cfg.model.test_cfg.nms_iou_thr = None
    cfg_path = str(d / 'cfg.py')
    cfg.dump(cfg_path)
    torch.manual_seed(0)
    model = MODELS.build(cfg.model)
    ckpt = str(d / 'model.pth')
    save_checkpoint({'state_dict': model.state_dict(), 'meta': {}}, ckpt)
    (d / 'calib.txt').write_text(CALIB)
    (d / 'denorm.txt').write_text(DENORM)
    return d, cfg_path, ckpt


def test_inferencer_on_arrays(tiny):
    from monogae.apis import MonoGAEInferencer
    d, cfg, ckpt = tiny
    inf = MonoGAEInferencer(cfg, ckpt, cam2img=str(d / 'calib.txt'),
                            denorm=str(d / 'denorm.txt'), score_thr=0.0)
    img = np.random.RandomState(0).randint(0, 255, (270, 480, 3), np.uint8)
    res = inf([img, img])
    assert len(res) == 2
    r = res[0]
    n = len(r['scores'])
    assert n > 0 and r['bboxes_3d'].shape == (n, 7) and r['bboxes'].shape == (n, 4)
    assert len(r['kitti_lines']) == n and len(r['kitti_lines'][0].split()) == 16
    # same image, same predictions (deterministic eval mode)
    np.testing.assert_allclose(res[0]['bboxes_3d'], res[1]['bboxes_3d'], atol=1e-5)
    # 2D boxes come back in the original image's pixels
    assert r['bboxes'][:, 2].max() <= 480 * 1.5
    # bf16 autocast: same number of finite predictions, depths close to fp32's
    fast = MonoGAEInferencer(cfg, ckpt, cam2img=str(d / 'calib.txt'),
                             denorm=str(d / 'denorm.txt'), score_thr=0.0, amp=True)
    rb = fast(img)[0]
    assert len(rb['scores']) == n and np.isfinite(rb['bboxes_3d']).all()
    assert abs(np.median(rb['bboxes_3d'][:, 2]) - np.median(r['bboxes_3d'][:, 2])) < \
        0.1 * np.median(r['bboxes_3d'][:, 2])


def test_inferencer_errors(tiny, tmp_path):
    from monogae.apis import CalibrationError, InferenceError, MonoGAEInferencer
    d, cfg, ckpt = tiny
    # the small config builds the camera ground prior: it needs the calibrated plane
    with pytest.raises(InferenceError, match='GenerateCameraGroundPrior.*denorm'):
        MonoGAEInferencer(cfg, ckpt, cam2img=str(d / 'calib.txt'))
    with pytest.raises(InferenceError, match='checkpoint not found'):
        MonoGAEInferencer(cfg, str(tmp_path / 'none.pth'), cam2img=np.eye(3))
    bad = tmp_path / 'bad.pth'
    bad.write_bytes(b'not a checkpoint')
    with pytest.raises(InferenceError, match='cannot be loaded'):
        MonoGAEInferencer(cfg, str(bad), cam2img=np.eye(3))
    calib = tmp_path / 'calib.txt'
    calib.write_text('P2: 1 2 3\n')
    with pytest.raises(CalibrationError, match=r'calib.txt.*P2.*3 numbers'):
        MonoGAEInferencer(cfg, ckpt, cam2img=str(calib))
    js = tmp_path / 'cam.json'
    js.write_text('{"cam_K": [1, 0, 0, 0, "x", 0, 0, 0, 1]}')
    with pytest.raises(CalibrationError, match='cam_K'):
        MonoGAEInferencer(cfg, ckpt, cam2img=str(js))
    with pytest.raises(CalibrationError, match='denorm'):
        MonoGAEInferencer(cfg, ckpt, cam2img=np.eye(3), denorm=[0, 0, 0, 1])
    inf = MonoGAEInferencer(cfg, ckpt, cam2img=str(d / 'calib.txt'),
                            denorm=str(d / 'denorm.txt'))
    with pytest.raises(InferenceError, match='HxWx3'):
        inf([np.zeros((10, 10), np.uint8)])


def test_infer_tool_on_a_folder(tiny, tmp_path):
    import cv2
    d, cfg, ckpt = tiny
    frames = tmp_path / 'frames'
    frames.mkdir()
    for i in range(2):
        cv2.imwrite(str(frames / f'{i:06d}.jpg'),
                    np.random.RandomState(i).randint(0, 255, (270, 480, 3), np.uint8))
    out = tmp_path / 'out'
    proc = subprocess.run([sys.executable, 'tools/infer.py', str(frames), '--calib',
                           str(d / 'calib.txt'), '--denorm', str(d / 'denorm.txt'),
                           '--config', cfg, '--checkpoint', ckpt, '--out', str(out),
                           '--score-thr', '0.0'], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((out / 'results.json').read_text())
    assert sorted(res) == ['000000', '000001']
    assert (out / 'kitti' / '000001.txt').read_text().count('\n') == len(res['000001']['scores'])
    assert (out / 'vis' / '000000_boxes.png').exists()
    proc = subprocess.run([sys.executable, 'tools/infer.py', str(tmp_path / 'missing.jpg'),
                           '--calib', str(d / 'calib.txt'), '--denorm', str(d / 'denorm.txt'),
                           '--config', cfg, '--checkpoint',
                           ckpt, '--out', str(out)], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode != 0 and 'input not found' in proc.stderr


def test_torchscript_export_matches_the_inferencer(tiny, tmp_path):
    """tools/export.py writes a graph that loads with torch.jit alone and decodes to the
    inferencer's boxes for the same frame."""
    from mmengine.dataset import pseudo_collate

    from monogae.apis import MonoGAEInferencer, OUTPUT_NAMES, decode_outputs
    d, cfg, ckpt = tiny
    out = tmp_path / 'graph.pt'
    r = subprocess.run([sys.executable, osp.join(ROOT, 'tools', 'export.py'), cfg, ckpt,
                        '--calib', str(d / 'calib.txt'), '--out', str(out),
                        '--denorm', str(d / 'denorm.txt'), '--ori-shape', '270', '480'],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert 'max abs difference' in r.stdout and out.is_file()
    graph = torch.jit.load(str(out))
    inf = MonoGAEInferencer(cfg, ckpt, cam2img=str(d / 'calib.txt'),
                            denorm=str(d / 'denorm.txt'), score_thr=0.0)
    img = np.random.RandomState(1).randint(0, 255, (270, 480, 3), np.uint8)
    ref = inf(img)[0]
    data = inf.model.data_preprocessor(pseudo_collate([inf._prepare(img, 0, 'x')]), False)
    with torch.no_grad():
        outs = graph(data['inputs']['imgs'])
    assert len(outs) == len(OUTPUT_NAMES)
    res3d, _ = decode_outputs(inf.model, outs, [ds.metainfo for ds in data['data_samples']])
    got = res3d[0].bboxes_3d.tensor.numpy()
    assert got.shape == ref['bboxes_3d'].shape and len(got) > 0
    np.testing.assert_allclose(got, ref['bboxes_3d'], atol=1e-3, rtol=1e-3)
    # the file runs with torch alone (no monogae, mmcv or mmdet imported)
    shape = tuple(data['inputs']['imgs'].shape)
    code = ('import sys, torch; g = torch.jit.load(sys.argv[1]); '
            f'o = g(torch.zeros{shape}); '
            "assert not any(m.startswith(('monogae', 'mmcv', 'mmdet')) for m in sys.modules); "
            'print(len(o))')
    alone = subprocess.run([sys.executable, '-c', code, str(out)], capture_output=True,
                           text=True, timeout=300)
    assert alone.returncode == 0 and alone.stdout.strip() == str(len(OUTPUT_NAMES)), \
        alone.stderr[-2000:]
    # clear error for a missing checkpoint
    bad = subprocess.run([sys.executable, osp.join(ROOT, 'tools', 'export.py'), cfg,
                          str(d / 'missing.pth'), '--calib', str(d / 'calib.txt'),
                          '--out', str(tmp_path / 'x.pt')],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and 'checkpoint not found' in bad.stderr


def test_inferencer_ground_frame(tiny):
    """frame='ground': the boxes also come in the ground frame of denorm, and go back."""
    from monogae.apis import InferenceError, MonoGAEInferencer
    from monogae.ground import camera_to_ground_boxes, ground_to_camera_boxes
    d, cfg, ckpt = tiny
    with pytest.raises(InferenceError, match='frame'):
        MonoGAEInferencer(cfg, ckpt, cam2img=str(d / 'calib.txt'), frame='world')
    with pytest.raises(InferenceError, match='denorm'):
        MonoGAEInferencer(cfg, ckpt, cam2img=str(d / 'calib.txt'), frame='ground')
    inf = MonoGAEInferencer(cfg, ckpt, cam2img=str(d / 'calib.txt'),
                            denorm=str(d / 'denorm.txt'), score_thr=0.0, frame='ground')
    img = np.random.RandomState(0).randint(0, 255, (270, 480, 3), np.uint8)
    r = inf(img)[0]
    assert r['frame'] == 'ground' and len(r['scores']) > 0
    g = r['bboxes_3d_ground']
    assert g.shape == r['bboxes_3d'].shape
    np.testing.assert_allclose(g, camera_to_ground_boxes(r['bboxes_3d'].astype(np.float64),
                                                         inf.denorm))
    np.testing.assert_allclose(ground_to_camera_boxes(g, inf.denorm)[:, :6],
                               r['bboxes_3d'][:, :6], atol=1e-4)
    # the ground z of a bottom centre is its height above the plane
    n, dd = inf.denorm[:3], inf.denorm[3]
    np.testing.assert_allclose(g[:, 2], r['bboxes_3d'][:, :3] @ n + dd, atol=1e-4)
    t = r['camera_to_ground']
    np.testing.assert_allclose(r['bboxes_3d'][:, :3] @ t[:3, :3].T + t[:3, 3], g[:, :3],
                               atol=1e-4)
    # the KITTI lines stay in the camera frame
    assert [float(v) for v in r['kitti_lines'][0].split()[11:14]] == pytest.approx(
        r['bboxes_3d'][0, :3].tolist(), abs=1e-3)


def test_infer_tool_ground_frame(tiny, tmp_path):
    """tools/infer.py --frame ground (in-process): ground-frame JSON, camera-frame KITTI
    files the project's reader parses, a note next to them."""
    import importlib.util

    import cv2
    from monogae.evaluation.kitti_format import list_label_ids, read_kitti_dir
    d, cfg, ckpt = tiny
    img = tmp_path / '000007.jpg'
    cv2.imwrite(str(img), np.random.RandomState(3).randint(0, 255, (270, 480, 3), np.uint8))
    spec = importlib.util.spec_from_file_location('infer_tool', osp.join(ROOT, 'tools', 'infer.py'))
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    out = tmp_path / 'out'
    base = [str(img), '--calib', str(d / 'calib.txt'), '--config', cfg, '--checkpoint', ckpt,
            '--score-thr', '0.0']
    with pytest.raises(SystemExit, match='--denorm'):
        tool.main(base + ['--out', str(out), '--frame', 'ground'])
    res = tool.main(base + ['--denorm', str(d / 'denorm.txt'), '--out', str(out),
                            '--frame', 'ground'])['000007']
    js = json.loads((out / 'results.json').read_text())['000007']
    assert js['frame'] == 'ground' and 'ground frame' in js['box_format']
    assert np.asarray(js['boxes_3d']).shape == (len(js['scores']), 7)
    assert np.asarray(js['camera_to_ground']).shape == (4, 4)
    assert 'CAMERA frame' in (out / 'kitti' / 'README.md').read_text()
    assert list_label_ids(str(out / 'kitti')) == ['000007']
    kitti = read_kitti_dir(str(out / 'kitti'), ['000007'], with_score=True)['000007']
    assert len(kitti['name']) == len(js['scores'])
    assert (out / 'vis' / '000007_boxes.png').exists() and res['frame'] == 'ground'


def test_inferencer_with_the_camera_ground_prior(tiny, tmp_path):
    """ground_prior='camera_map': the camera's points come from the training data's
    file; the plane map starts at the camera map, not at the calibrated plane."""
    import monogae  # noqa: F401
    from mmdet3d.registry import MODELS
    from mmengine.runner import save_checkpoint

    from monogae.apis import InferenceError, MonoGAEInferencer
    from monogae.apis.calib import read_cam2img, read_denorm
    from monogae.ground import backproject_to_plane
    from monogae.ground.camera_prior import camera_key, save_camera_ground_points
    d, cfg_path, _ = tiny
    cfg = Config.fromfile(cfg_path)
    # the small config builds the camera ground prior (and its test pipeline the map)
    assert [s['type'] for s in cfg.test_dataloader.dataset.pipeline][-2:] == [
        'GenerateCameraGroundPrior', 'PackMonoGAEInputs']
    assert cfg.model.ground_prior == 'camera_map'
    path = str(tmp_path / 'cfg.py')
    cfg.dump(path)
    torch.manual_seed(0)
    ckpt = str(tmp_path / 'model.pth')
    save_checkpoint({'state_dict': MODELS.build(cfg.model).state_dict(), 'meta': {}}, ckpt)
    cam, den = read_cam2img(str(d / 'calib.txt')), read_denorm(str(d / 'denorm.txt'))
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(0, 480, 400), rng.uniform(150, 270, 400)], 1)
    pts = backproject_to_plane(uv, cam, den)[0]
    pts = pts - 0.5 * den[None, :3]  # the camera's ground lies 0.5 m below G
    save_camera_ground_points(str(tmp_path / 'cams.pkl'), {camera_key(cam, den): dict(
        points=pts, cam2img=cam, denorm=den, frames=1, objects=len(pts))})
    img = np.random.RandomState(0).randint(0, 255, (270, 480, 3), np.uint8)
    kw = dict(cam2img=str(d / 'calib.txt'), denorm=str(d / 'denorm.txt'), score_thr=0.0)
    inf = MonoGAEInferencer(path, ckpt, camera_ground_points=str(tmp_path / 'cams.pkl'), **kw)
    prepared = inf._prepare(img, 0, 'img')['data_samples'].ground_prior_map
    lower = prepared[3].max()  # cells inside the triangles carry the lowered ground
    assert float(lower) == pytest.approx(float(den[3]) + 0.5, abs=0.02)
    assert len(inf(img)[0]['scores']) > 0
    # without the file the prior is the calibrated plane (warned)
    plain = MonoGAEInferencer(path, ckpt, **kw)
    flat = plain._prepare(img, 0, 'img')['data_samples'].ground_prior_map
    plane = torch.as_tensor(den / np.linalg.norm(den[:3]), dtype=flat.dtype)
    torch.testing.assert_close(flat, plane[:, None, None].expand_as(flat))
    assert len(plain(img)[0]['scores']) > 0
    with pytest.raises(InferenceError, match='missing.pkl'):
        MonoGAEInferencer(path, ckpt, camera_ground_points=str(tmp_path / 'missing.pkl'), **kw)

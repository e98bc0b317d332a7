"""Synthetic roadside scene generator: layouts, determinism, scene statistics, rendering."""
import filecmp
import json
import math
import os
import os.path as osp
import time

import cv2
import numpy as np
import pytest

from monogae.datasets.synthetic import make_site, make_synthetic
from monogae.datasets.synthetic.render import render_background, render_frame
from monogae.datasets.synthetic.scene import CLASS_BY_NAME, SceneObject


def _tree(root):
    out = []
    for d, _, files in os.walk(root):
        out += [osp.relpath(osp.join(d, f), root) for f in files]
    return sorted(out)


@pytest.fixture(scope='module')
def dair(tmp_path_factory):
    out = str(tmp_path_factory.mktemp('syn') / 'dair')
    gt = make_synthetic('dair-v2x-i', out, frames=8, seed=5, val_frames=2, test_frames=1,
                        sites=2, verbose=False)
    return out, gt


def test_dair_layout(dair):
    out, gt = dair
    files = set(_tree(out))
    for fid in ('000000', '000009'):
        for f in (f'image/{fid}.jpg', f'calib/camera_intrinsic/{fid}.json',
                  f'calib/virtuallidar_to_camera/{fid}.json'):
            assert f in files
    assert 'label/camera/000000.json' in files
    assert 'label/camera/000010.json' not in files  # the test frame has no labels
    split = json.load(open(osp.join(out, 'single-infrastructure-split-data.json')))
    assert split == {'train': [f'{i:06d}' for i in range(8)], 'val': ['000008', '000009'],
                     'test': ['000010']}
    info = json.load(open(osp.join(out, 'data_info.json')))
    assert len(info) == 11 and info[0]['label_camera_std_path'] == 'label/camera/000000.json'
    assert 'label_camera_std_path' not in info[10]
    lab = json.load(open(osp.join(out, 'label/camera/000000.json')))
    o = lab[0]
    assert set(o) >= {'type', 'truncated_state', 'occluded_state', 'alpha', '2d_box',
                      '3d_dimensions', '3d_location', 'rotation'}
    assert isinstance(o['2d_box']['xmin'], str)  # numbers as strings, like the real files
    k = json.load(open(osp.join(out, 'calib/camera_intrinsic/000000.json')))['cam_K']
    assert len(k) == 9 and abs(k[2] - 960 * 0.25) < 5
    img = cv2.imread(osp.join(out, 'image/000000.jpg'))
    assert img.shape == (270, 480, 3) and img.std() > 15
    # site 1 writes a non-orthonormal rotation (det ~0.8, like real DAIR-V2X-I files)
    m = np.array(json.load(open(osp.join(out, 'calib/virtuallidar_to_camera/000001.json')))['rotation'])
    assert np.linalg.det(m) < 0.9


def test_determinism(dair, tmp_path):
    out, _ = dair
    again = str(tmp_path / 'again')
    make_synthetic('dair-v2x-i', again, frames=8, seed=5, val_frames=2, test_frames=1, sites=2,
                   verbose=False)
    assert _tree(out) == _tree(again)
    match, mismatch, errors = filecmp.cmpfiles(out, again, _tree(out), shallow=False)
    assert not mismatch and not errors
    other = str(tmp_path / 'other')
    make_synthetic('dair-v2x-i', other, frames=2, seed=6, val_frames=1, sites=2, verbose=False)
    assert not filecmp.cmp(osp.join(out, 'label/camera/000000.json'),
                           osp.join(other, 'label/camera/000000.json'), shallow=False)


def test_scene_statistics(dair):
    out, gt = dair
    w, h = gt['image_size']
    for s in gt['sites']:
        assert 5 <= s['cam_height'] <= 8 and 8 <= s['pitch_deg'] <= 20 and abs(s['roll_deg']) <= 2.5
        np.testing.assert_allclose(s['plane'][3], s['cam_height'], atol=1e-9)
    ground_z, types = [], set()
    for fid, f in gt['frames'].items():
        objs = f['objects']
        assert 3 <= len(objs) <= 30, fid
        for o in objs:
            types.add(o['fine_type'])
            assert 10 <= o['depth'] <= 120
            x1, y1, x2, y2 = o['box2d']
            assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
            vx1, vy1, vx2, vy2 = o['visible_box2d']
            assert x1 <= vx1 and y1 <= vy1 and vx2 <= x2 and vy2 <= y2
            occ = 1 - o['visible_fraction']
            assert o['occluded_state'] == (0 if occ < 0.05 else 1 if occ < 0.5 else 2)
            assert (o['truncated_state'] == 0) == (o['truncation'] <= 0.005)
            if o['truncated_state'] == 0:
                assert x1 > 0 or x2 < w
            ground_z.append(o['ground_z'])
            # the object stands on the local (non-flat) ground
            c = np.array(o['center_world'])
            assert abs(c[2] - o['size_lwh'][2] / 2 - o['ground_z']) < 1e-9
    assert {'car', 'pedestrian'} <= types and len(types) >= 4
    ground_z = np.array(ground_z)
    assert ground_z.std() > 0.03 and np.abs(ground_z).max() < 3.0  # gentle, not flat


def test_extra_train_frames_keep_the_held_out_frames(dair, tmp_path):
    """More training frames come after the val and test frames: those stay the same files."""
    out, _ = dair
    more = str(tmp_path / 'more')
    gt = make_synthetic('dair-v2x-i', more, frames=8, seed=5, val_frames=2, test_frames=1,
                        sites=2, verbose=False, extra_train_frames=3)
    split = json.load(open(osp.join(more, 'single-infrastructure-split-data.json')))
    assert split == {'train': [f'{i:06d}' for i in range(8)] + ['000011', '000012', '000013'],
                     'val': ['000008', '000009'], 'test': ['000010']}
    assert len(json.load(open(osp.join(more, 'data_info.json')))) == 14
    held_out = [f'{k}/{fid}.{ext}' for fid in ('000008', '000009', '000010')
                for k, ext in (('image', 'jpg'), ('calib/camera_intrinsic', 'json'),
                               ('calib/virtuallidar_to_camera', 'json'))]
    held_out += ['label/camera/000008.json', 'label/camera/000009.json',
                 'label/camera/000000.json']
    match, mismatch, errors = filecmp.cmpfiles(out, more, held_out, shallow=False)
    assert sorted(match) == sorted(held_out) and not mismatch and not errors
    # the further frames are new labelled scenes on the same sites
    assert gt['frames']['000011']['split'] == 'train' and gt['frames']['000011']['objects']
    assert {gt['frames'][f]['site'] for f in ('000011', '000012')} == {0, 1}
    assert not filecmp.cmp(osp.join(more, 'label/camera/000011.json'),
                           osp.join(more, 'label/camera/000000.json'), shallow=False)
    with pytest.raises(ValueError, match='extra-train-frames'):
        make_synthetic('dair-v2x-i', str(tmp_path / 'bad'), 1, extra_train_frames=-1)


def test_rope3d_layout(tmp_path):
    out = str(tmp_path / 'rope')
    make_synthetic('rope3d', out, frames=2, seed=1, val_frames=1, sites=2, verbose=False)
    ids = open(osp.join(out, 'training/train.txt')).read().split()
    vids = open(osp.join(out, 'validation/val.txt')).read().split()
    assert len(ids) == 2 and len(vids) == 1 and not ids[0].isdigit()
    for fid, split in ((ids[0], 'training'), (vids[0], 'validation')):
        assert osp.isfile(osp.join(out, f'{split}-image_2', f'{fid}.jpg'))
        p2 = open(osp.join(out, split, 'calib', f'{fid}.txt')).read().split()
        assert p2[0] == 'P2:' and len(p2) == 13
        den = np.array(open(osp.join(out, split, 'denorm', f'{fid}.txt')).read().split(), float)
        assert den[1] < 0 and abs(np.linalg.norm(den[:3]) - 1) < 1e-6 and 5 <= den[3] <= 8
        for ln in open(osp.join(out, split, 'label_2', f'{fid}.txt')).read().splitlines():
            parts = ln.split()
            assert len(parts) == 15 and parts[0] == parts[0].lower()


def test_occlusion_and_painter_order():
    """A car straight behind a bus is drawn first and reported as occluded."""
    site = make_site(seed=0, index=0, width=480, height=270)
    bg = render_background(site)
    cam = site.cam_center
    fwd = np.array([math.cos(site.yaw), math.sin(site.yaw)])
    objs = []
    for dist, name in ((40.0, 'car'), (25.0, 'bus')):
        xy = cam[:2] + dist * fwd
        spec = CLASS_BY_NAME[name]
        objs.append(SceneObject(spec, xy, float(site.ground.height(xy[None])[0]),
                                site.yaw + math.pi / 2, np.array(spec.size_mean),
                                np.array([200.0, 30, 30]), np.array([30.0, 30, 30])))
    img, rec = render_frame(site, bg, objs, np.random.default_rng(0))
    car, bus = rec
    assert bus['visible_fraction'] == pytest.approx(1.0)
    assert car['visible_fraction'] < 0.5 and car['own_px'] > 0
    # the car's silhouette lies behind the bus' one in the image
    cx = (car['box2d'][0] + car['box2d'][2]) / 2
    assert bus['box2d'][0] < cx < bus['box2d'][2]
    # same objects, bus removed: the car is fully visible
    _, rec2 = render_frame(site, bg, objs[:1], np.random.default_rng(0))
    assert rec2[0]['visible_fraction'] == pytest.approx(1.0)
    assert rec2[0]['box2d'] == car['box2d']


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match='format'):
        make_synthetic('kitti', str(tmp_path), 1)
    with pytest.raises(ValueError, match='scale'):
        make_synthetic('rope3d', str(tmp_path), 1, scale=3.0)
    with pytest.raises(ValueError, match='test-frames'):
        make_synthetic('rope3d', str(tmp_path), 1, test_frames=2)


@pytest.mark.slow
def test_speed_100_frames(tmp_path):
    t0 = time.time()
    make_synthetic('dair-v2x-i', str(tmp_path / 'speed'), frames=100, val_frames=0, seed=0,
                   verbose=False)
    assert time.time() - t0 < 60

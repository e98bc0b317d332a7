"""The camera ground prior: a fixed camera's ground from its training annotations
(monogae.ground.camera_prior), its transforms, the dataset option and the detector's
``ground_prior='camera_map'``."""
import copy
import os.path as osp
import pickle

import mmengine
import numpy as np
import pytest
import torch
from mmengine.registry import DefaultScope

from monogae.ground import (backproject_to_plane, grid_centers, point_plane_height,
                            pose_to_plane)
from monogae.ground.camera_prior import (camera_ground_map, camera_ground_points,
                                         camera_key, load_camera_ground_points,
                                         match_camera, merge_bev, points_without_frame,
                                         save_camera_ground_points)
from monogae.transforms import (ExtrinsicPerturbation, GenerateCameraGroundPrior,
                                PackMonoGAEInputs, RandomFlipMono3D, make_results)


@pytest.fixture(autouse=True)
def _mmdet3d_scope():
    with DefaultScope.overwrite_default_scope('mmdet3d'):
        yield


CAM = np.array([[600.0, 0.0, 480.0, 0.0], [0.0, 600.0, 270.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0]])
HW = (540, 960)


def _bumpy_ground(n, seed=0):
    """Points of a non-flat ground seen by a pitched, rolled camera: the plane G
    (height 6 m, pitch 14 deg, roll 2 deg) plus 0.4 m sin(z / 9) along its normal."""
    plane = pose_to_plane(6.0, np.deg2rad(14.0), np.deg2rad(2.0))
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(0, HW[1], n), rng.uniform(HW[0] * 0.35, HW[0], n)], 1)
    pts = backproject_to_plane(uv, CAM, plane)[0]
    pts = pts[(pts[:, 2] > 8) & (pts[:, 2] < 120)]
    return plane, _lift(pts, plane)


def _lift(pts, plane):
    # along the unit normal (b < 0: it points up in the y-down camera frame)
    return pts + (0.4 * np.sin(pts[:, 2] / 9.0))[:, None] * plane[None, :3]


def _infos(plane, points, per_frame=10, cam=CAM):
    out = []
    for k in range(0, len(points), per_frame):
        out.append(dict(sample_idx=k, images=dict(CAM2=dict(cam2img=cam.tolist())),
                        denorm=plane.tolist(),
                        instances=[dict(bbox_3d=[*p, 4.0, 1.5, 1.8, 0.0])
                                   for p in points[k:k + per_frame]]))
    return out


def test_camera_key_groups_frames_of_one_camera():
    plane = pose_to_plane(6.0, np.deg2rad(12.0), 0.0)
    k = camera_key(CAM, plane)
    assert camera_key(CAM[:3, :3] + 1e-7, plane * 3.0) == k  # scale, 3x3 and rounding
    assert camera_key(CAM, plane * [-1e-9 + 1, 1, 1, 1]) == k
    assert camera_key(CAM, pose_to_plane(6.0, np.deg2rad(12.5), 0.0)) != k
    cam2 = CAM.copy()
    cam2[0, 2] += 1.0
    assert camera_key(cam2, plane) != k
    with pytest.raises(ValueError, match='plane'):
        camera_key(CAM, [0, 0, 0, 1])


def test_match_camera_tolerates_rounding_but_not_another_camera():
    plane = pose_to_plane(6.0, np.deg2rad(12.0), 0.0)
    other = pose_to_plane(6.5, np.deg2rad(12.0), 0.0)
    table = {camera_key(CAM, p): dict(cam2img=CAM, denorm=p) for p in (plane, other)}
    assert match_camera(table, CAM, plane) == camera_key(CAM, plane)
    # a calibration parsed with other rounding: a plane component just across a
    # rounding boundary of the key, the focal length 0.004 px off
    cam = CAM.copy()
    cam[0, 0] += 0.004
    near = plane + [0, 0, 0.00006, 0.0]
    assert camera_key(cam, near) != camera_key(CAM, plane)
    assert match_camera(table, cam, near) == camera_key(CAM, plane)
    far = CAM.copy()
    far[1, 2] += 3.0
    assert match_camera(table, far, plane) is None
    assert match_camera(table, CAM, pose_to_plane(6.0, np.deg2rad(14.0), 0.0)) is None


def test_camera_map_recovers_a_bumpy_ground_better_than_the_plane():
    plane, pts = _bumpy_ground(3000)
    table = camera_ground_points(_infos(plane, pts), bev_cell=1.0)
    (key, entry), = table.items()
    assert key == camera_key(CAM, plane) and entry['frames'] == -(-len(pts) // 10)
    assert entry['objects'] == len(pts) and 0 < len(entry['points']) < len(pts)
    gmap, refined = camera_ground_map(CAM, plane, entry['points'], HW, stride=16)
    assert refined.mean() > 0.4 and (gmap[..., 1] < 0).all()
    np.testing.assert_allclose(np.linalg.norm(gmap[..., :3], axis=-1), 1.0, atol=1e-5)
    # the depth of each refined cell's ray on its map plane against the true surface
    uv = grid_centers(HW, 16)[refined]
    on_g = backproject_to_plane(uv, CAM, plane)[0]
    on_map = backproject_to_plane(uv, CAM, gmap[refined].astype(np.float64))[0]
    true = on_g.copy()
    for _ in range(30):  # fixed point of the ray on the bumpy surface n.p + d = bump(z)
        shifted = plane[None] - np.outer(0.4 * np.sin(true[:, 2] / 9.0), [0, 0, 0, 1])
        true = backproject_to_plane(uv, CAM, shifted)[0]
    err_map = np.median(np.abs(on_map[:, 2] - true[:, 2]))
    err_g = np.median(np.abs(on_g[:, 2] - true[:, 2]))
    assert err_map < 0.25 * err_g, (err_map, err_g)


def test_no_points_give_the_calibrated_plane():
    plane = pose_to_plane(6.0, np.deg2rad(12.0), 0.0)
    gmap, refined = camera_ground_map(CAM, plane, np.zeros((0, 3)), HW, stride=16)
    assert not refined.any()
    np.testing.assert_allclose(gmap, np.broadcast_to(plane, gmap.shape), atol=1e-6)


def test_file_round_trip_and_bad_files(tmp_path):
    plane, pts = _bumpy_ground(200)
    table = camera_ground_points(_infos(plane, pts), bev_cell=0.0)
    path = str(tmp_path / 'cams.pkl')
    save_camera_ground_points(path, table, meta=dict(source='x'))
    back = load_camera_ground_points(path)
    (k, v), = back.items()
    np.testing.assert_allclose(v['points'], pts, atol=1e-4)  # bev_cell 0 keeps all
    with pytest.raises(FileNotFoundError, match='missing.pkl'):
        load_camera_ground_points(str(tmp_path / 'missing.pkl'))
    bad = tmp_path / 'bad.pkl'
    bad.write_bytes(b'\x80\x04garbage')
    with pytest.raises(ValueError, match='bad.pkl'):
        load_camera_ground_points(str(bad))
    other = tmp_path / 'other.pkl'
    other.write_bytes(pickle.dumps(dict(data_list=[])))
    with pytest.raises(ValueError, match='not a camera ground points file'):
        load_camera_ground_points(str(other))
    data = pickle.loads(open(path, 'rb').read())
    data['cameras'][k]['points'][0, 1] = np.nan
    nan = tmp_path / 'nan.pkl'
    nan.write_bytes(pickle.dumps(data))
    with pytest.raises(ValueError, match='non-finite'):
        load_camera_ground_points(str(nan))


def test_merge_bev_is_the_per_cell_median_and_a_frame_can_be_left_out():
    pts = np.array([[0.1, 5.0, 10.2], [0.4, 5.2, 10.9], [0.9, 5.9, 10.5],  # one cell
                    [3.5, 6.0, 20.0], [3.2, 6.4, 20.1]])  # another
    got = merge_bev(pts, 1.0)
    want = np.array([[0.4, 5.2, 10.5], [3.35, 6.2, 20.05]])
    np.testing.assert_allclose(got[np.argsort(got[:, 0])], want, atol=1e-6)
    np.testing.assert_array_equal(merge_bev(pts, 0.0), pts.astype(np.float32))
    plane, p2 = _bumpy_ground(60)
    infos = _infos(plane, p2, per_frame=10)
    entry, = camera_ground_points(infos, bev_cell=0.0).values()
    np.testing.assert_allclose(points_without_frame(entry, 10), np.delete(p2, range(10, 20), 0),
                               atol=1e-5)
    np.testing.assert_array_equal(points_without_frame(entry, 'not a frame'), entry['points'])


def test_nan_boxes_are_skipped_and_counted(caplog):
    plane, pts = _bumpy_ground(50)
    infos = _infos(plane, pts)
    infos[0]['instances'][0]['bbox_3d'][0] = float('nan')
    table = camera_ground_points(infos, bev_cell=0.0, logger=None)
    assert next(iter(table.values()))['objects'] == len(pts) - 1


def _results_with_points(seed=4):
    r = make_results(30, seed=seed, bump=0.3)
    # the camera's points: this frame's bottom centres and a second frame's
    other = make_results(30, seed=seed + 1, bump=0.3)
    pts = np.concatenate([r['gt_bboxes_3d'].bottom_center.numpy(),
                          other['gt_bboxes_3d'].bottom_center.numpy()])
    r['ground_points'] = pts.astype(np.float32)
    return r


def test_flipped_frame_prior_equals_flipped_prior():
    r = _results_with_points()
    gen = GenerateCameraGroundPrior(stride=16)
    m = gen(copy.deepcopy(r))['ground_prior_map']
    f = gen(RandomFlipMono3D(flip_ratio=1.0)(copy.deepcopy(r)))['ground_prior_map']
    assert (m != r['denorm']).any(axis=-1).mean() > 0.2  # refined somewhere
    np.testing.assert_allclose(f, m[:, ::-1] * np.array([-1, 1, 1, 1], np.float32), atol=1e-5)
    assert gen.totals['frames'] == 2 and gen.totals['calibrated_plane_only'] == 0


def test_prior_cache_returns_the_same_map_and_misses_on_changed_inputs():
    """The LRU cache of GenerateCameraGroundPrior: a repeated frame is a hit with the
    uncached map (a copy: editing it does not change the cache); moved points or a
    flip are misses; cache_size bounds the entries."""
    r = _results_with_points()
    ref = GenerateCameraGroundPrior(stride=16, cache_size=0)(copy.deepcopy(r))
    gen = GenerateCameraGroundPrior(stride=16, cache_size=2)
    a = gen(copy.deepcopy(r))['ground_prior_map']
    a[:] = 0.0
    b = gen(copy.deepcopy(r))['ground_prior_map']
    np.testing.assert_array_equal(b, ref['ground_prior_map'])
    assert gen.totals['cache_hits'] == 1
    moved = copy.deepcopy(r)
    moved['ground_points'] = moved['ground_points'] + np.float32(0.3)
    c = gen(moved)['ground_prior_map']
    assert not np.allclose(c, b)
    gen(RandomFlipMono3D(flip_ratio=1.0)(copy.deepcopy(r)))
    assert gen.totals['cache_hits'] == 1 and len(gen._cache) == 2


def test_perturbation_moves_the_points_with_the_camera():
    r = _results_with_points()
    h0 = point_plane_height(r['ground_points'].astype(np.float64), r['denorm'])
    p = ExtrinsicPerturbation(roll_std=2.0, pitch_std=2.0, seed=3)(copy.deepcopy(r))
    assert not np.allclose(p['ground_points'], r['ground_points'], atol=1e-3)
    np.testing.assert_allclose(
        point_plane_height(p['ground_points'].astype(np.float64), p['denorm']), h0, atol=1e-4)


def test_prior_is_packed_and_missing_points_are_named():
    r = _results_with_points()
    r = GenerateCameraGroundPrior(stride=16)(r)
    sample = PackMonoGAEInputs(keys=['img'])(r)['data_samples']
    assert tuple(sample.ground_prior_map.shape) == (4, 32, 58)
    torch.testing.assert_close(sample.ground_prior_map,
                               torch.from_numpy(r['ground_prior_map']).permute(2, 0, 1))
    with pytest.raises(KeyError, match='camera_ground_points'):
        GenerateCameraGroundPrior()(make_results(3, seed=1))


def test_converter_writes_the_training_cameras_and_the_dataset_attaches_them(tmp_path):
    from mmengine.registry import init_default_scope

    from monogae.datasets import DairV2XIDataset
    from monogae.datasets.converters import convert_dair_v2x_i
    from monogae.datasets.synthetic import make_synthetic
    init_default_scope('mmdet3d')
    raw, out = str(tmp_path / 'raw'), str(tmp_path / 'data')
    make_synthetic('dair-v2x-i', raw, frames=6, seed=21, val_frames=2, sites=2,
                   verbose=False)
    convert_dair_v2x_i(raw, out, split_file=osp.join(raw, 'split.json'), workers=1,
                       log=lambda *a, **k: None)
    path = osp.join(out, 'dair_v2x_i_camera_ground_points.pkl')
    cams = load_camera_ground_points(path)
    train = mmengine.load(osp.join(out, 'dair_v2x_i_infos_train.pkl'))['data_list']
    n_train = sum(len(i['instances']) for i in train)
    assert sum(v['objects'] for v in cams.values()) == n_train  # training labels only
    assert sum(v['frames'] for v in cams.values()) == len(train)
    load = [dict(type='LoadImageFromFileMono3D'),
            dict(type='GenerateCameraGroundPrior', stride=16),
            dict(type='PackMonoGAEInputs', keys=['img'])]
    ds = DairV2XIDataset(data_root=out, ann_file='dair_v2x_i_infos_val.pkl', pipeline=load,
                         test_mode=True, camera_ground_points='dair_v2x_i_camera_ground_points.pkl')
    for i in range(len(ds)):
        info = ds.get_data_info(i)
        assert info['camera_key'] in cams
        np.testing.assert_array_equal(info['ground_points'], cams[info['camera_key']]['points'])
        assert ds[i]['data_samples'].ground_prior_map.shape == (4, 17, 30)
    # a training frame's prior leaves its own objects out (a test frame's cannot hold
    # its labels either)
    tr = DairV2XIDataset(data_root=out, ann_file='dair_v2x_i_infos_train.pkl', pipeline=load,
                         camera_ground_points='dair_v2x_i_camera_ground_points.pkl')
    for i in range(len(tr)):
        info = tr.get_data_info(i)
        entry = cams[info['camera_key']]
        own = np.array([inst['bbox_3d'][:3] for inst in info['instances']]).reshape(-1, 3)
        others = entry['object_points'][entry['object_frames'] != str(info['sample_idx'])]
        assert len(others) == entry['objects'] - len(own)
        np.testing.assert_array_equal(info['ground_points'], merge_bev(others, 1.0))
    # a camera the file does not hold: no points, the prior is the calibrated plane
    save_camera_ground_points(str(tmp_path / 'none.pkl'), {})
    ds2 = DairV2XIDataset(data_root=out, ann_file='dair_v2x_i_infos_val.pkl', pipeline=load,
                          test_mode=True, camera_ground_points=str(tmp_path / 'none.pkl'))
    assert ds2.get_data_info(0)['ground_points'].shape == (0, 3)
    prior = ds2[0]['data_samples'].ground_prior_map
    den = torch.as_tensor(ds2.get_data_info(0)['denorm'])
    torch.testing.assert_close(prior, (den / den[:3].norm())[:, None, None].expand_as(prior))


@pytest.mark.usefixtures('one_thread')
def test_detector_predicts_a_residual_on_the_camera_map_and_trains():
    from mmdet3d.registry import MODELS
    from mmengine import Config

    from monogae.models.testing import ground_branch_outputs, make_fake_batch
    root = osp.dirname(osp.dirname(osp.abspath(__file__)))
    cfg = copy.deepcopy(Config.fromfile(
        osp.join(root, 'configs', '_base_', 'models', 'monogae_r18_small.py')).model)
    cfg.num_queries = 10
    cfg.ground_prior = 'camera_map'
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.init_weights()
    batch = make_fake_batch(2, (64, 128), num_objects=(2, 1), seed=0)
    # per-cell priors: two different planes, left and right half of the first frame
    left = torch.tensor([0.0, -0.98, -0.2, 6.0])
    right = torch.tensor([0.1, -0.97, -0.22, 6.5])
    left[:3] /= left[:3].norm()
    right[:3] /= right[:3].norm()
    prior0 = left[:, None, None].repeat(1, 4, 8)
    prior0[:, :, 4:] = right[:, None, None]
    prior1 = right[:, None, None].repeat(1, 4, 8)
    batch['data_samples'][0].ground_prior_map = prior0
    batch['data_samples'][1].ground_prior_map = prior1
    data, feats, prior, gmap = ground_branch_outputs(model, batch)
    assert len(prior) == 2  # one map per frame; the module pads each to its grid
    prior = torch.stack(prior)
    with torch.no_grad():
        zero = model.forward_ground(feats, prior=torch.zeros_like(prior))['ground_map']
    assert gmap.shape == (2, 4, 4, 8)
    # the prediction is the prior plus a residual that does not depend on it
    torch.testing.assert_close(gmap - zero, torch.stack([prior0, prior1]))
    # a fresh predictor starts at the prior
    assert torch.allclose(gmap[0, :, :, :4].mean((1, 2)), left, atol=0.05)
    assert torch.allclose(gmap[0, :, :, 4:].mean((1, 2)), right, atol=0.05)
    # a frame smaller than the grid: its edge cells carry on
    small = model.ground_module(feats, prior=prior[:, :, :3, :7])['ground_map']
    edge = prior[:, :, [0, 1, 2, 2]][..., [0, 1, 2, 3, 4, 5, 6, 6]]
    torch.testing.assert_close(small - zero, edge)
    # frames of different sizes in one batch: each map is padded to the grid once
    mixed = model.ground_module(feats, prior=[prior0, prior1[:, :3, :7]])['ground_map']
    torch.testing.assert_close(mixed - zero, torch.stack([prior0, edge[1]]))
    with pytest.raises(ValueError, match='prior map 1'):
        model.ground_module(feats, prior=[prior0, prior1.repeat(1, 2, 1)])
    model.train()
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    losses = model.loss(data['inputs'], data['data_samples'])
    assert torch.isfinite(sum(v for k, v in losses.items() if 'loss' in k))
    del batch['data_samples'][1].ground_prior_map
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    with pytest.raises(KeyError, match='GenerateCameraGroundPrior'):
        model.loss(data['inputs'], data['data_samples'])


def test_create_data_writes_the_file_from_an_existing_info_file(tmp_path, capsys):
    import importlib.util
    root = osp.dirname(osp.dirname(osp.abspath(__file__)))
    spec = importlib.util.spec_from_file_location(
        'create_data', osp.join(root, 'tools', 'create_data.py'))
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    plane, pts = _bumpy_ground(100)
    info = tmp_path / 'dair_v2x_i_infos_train.pkl'
    mmengine.dump(dict(metainfo=dict(classes=['Car']), data_list=_infos(plane, pts)),
                  str(info))
    assert tool.main(['camera-ground-points', '--info', str(info)]) == 0
    cams = load_camera_ground_points(str(tmp_path / 'dair_v2x_i_camera_ground_points.pkl'))
    assert next(iter(cams.values()))['objects'] == len(pts)
    bad = tmp_path / 'bad_infos_train.pkl'
    bad.write_bytes(b'not a pickle')
    assert tool.main(['camera-ground-points', '--info', str(bad)]) == 2
    assert 'bad_infos_train.pkl' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tool.main(['camera-ground-points'])  # --info is required


@pytest.mark.usefixtures('one_thread')
def test_ground_depth_candidates_can_sample_the_prior_itself():
    """``MonoGAE(ground_depth_map='prior')``: the heads' ground-plane candidates sample
    the camera ground map, not the predicted map: the decoder head's ground depth is
    the ray-plane depth on the prior (whatever the ground predictor outputs), while the
    predicted map still gets its loss."""
    from mmdet3d.registry import MODELS
    from mmengine import Config

    from monogae.models.testing import make_fake_batch
    root = osp.dirname(osp.dirname(osp.abspath(__file__)))
    cfg = copy.deepcopy(Config.fromfile(
        osp.join(root, 'configs', '_base_', 'models', 'monogae_r18_small.py')).model)
    cfg.update(num_queries=10, ground_prior='camera_map', ground_depth_map='prior',
               proposal_head=dict(type='DenseProposalHead', reg_radius=1))
    cfg.bbox_head.update(depth_from_ground='pred', refine_proposals=True)
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    model.init_weights()
    batch = make_fake_batch(2, (64, 128), num_objects=(2, 1), seed=0)
    plane = torch.tensor([0.05, -0.97, -0.2, 6.0])
    plane[:3] /= plane[:3].norm()
    tilted = torch.tensor([0.0, -0.99, -0.12, 5.0])
    tilted[:3] /= tilted[:3].norm()
    for ds, p in zip(batch['data_samples'], (plane, tilted)):
        ds.ground_prior_map = p[:, None, None].repeat(1, 4, 8)
    model.eval()
    with torch.no_grad():
        data = model.data_preprocessor(copy.deepcopy(batch), False)
        head_in, ground_out = model._run(data['inputs'], data['data_samples'])
        # the map of the candidates is the prior, not the prediction
        torch.testing.assert_close(head_in['ground_map'][0, :, 2, 3], plane)
        torch.testing.assert_close(head_in['ground_map'][1, :, 0, 0], tilted)
        assert not torch.allclose(ground_out['ground_map'], head_in['ground_map'])
        model.ground_module.pred_out.bias.add_(0.3)  # a different predicted map...
        head_in2, ground_out2 = model._run(data['inputs'], data['data_samples'])
        assert not torch.allclose(ground_out2['ground_map'], ground_out['ground_map'])
        # ... leaves the candidates as they are
        torch.testing.assert_close(head_in2['ground_map'], head_in['ground_map'])
        # the head's ground depth from that map is the one on the frame's prior plane
        metas = [ds.metainfo for ds in data['data_samples']]
        center = torch.tensor([[0.3, 0.7], [0.6, 0.8]])[None, None].repeat(1, 2, 1, 1)
        height = torch.full((1, 2, 2), 1.5)
        got, _ = model.bbox_head.ground_depth(center, height, metas, head_in['ground_map'])
        model.bbox_head.depth_from_ground = 'denorm'
        for b, p in enumerate((plane, tilted)):
            metas[b] = dict(metas[b], denorm=p.tolist())
        ref, _ = model.bbox_head.ground_depth(center, height, metas)
        model.bbox_head.depth_from_ground = 'pred'
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4)
    model.train()
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    losses = model.loss(data['inputs'], data['data_samples'])
    assert 'loss_ground' in losses and torch.isfinite(losses['loss_ground'])
    cfg.ground_prior = None
    with pytest.raises(ValueError, match='ground_depth_map'):
        MODELS.build(cfg)

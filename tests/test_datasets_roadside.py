"""DairV2XIDataset / Rope3DDataset: synthetic raw -> converter -> dataset -> pipeline."""
import copy
import importlib.util
import os.path as osp

import cv2
import mmengine
import numpy as np
import pytest
from mmengine.registry import init_default_scope

from monogae.datasets import DairV2XIDataset, Rope3DDataset, convert_dair_v2x_i, convert_rope3d
from monogae.datasets.geometry import (box_iou_2d, ground_aligned_corners, point_plane_height,
                                       project_points)
from monogae.datasets.synthetic import make_synthetic

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
LOAD = [dict(type='LoadImageFromFileMono3D'),
        dict(type='LoadAnnotations3D', with_bbox=True, with_label=True, with_attr_label=False,
             with_bbox_3d=True, with_label_3d=True, with_bbox_depth=True)]


def _quiet(*a, **k):
    pass


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    init_default_scope('mmdet3d')
    base = tmp_path_factory.mktemp('roadside')
    dair_raw, dair = str(base / 'dair_raw'), str(base / 'dair')
    gt_d = make_synthetic('dair-v2x-i', dair_raw, frames=6, seed=21, val_frames=2, test_frames=1,
                          sites=2, verbose=False)
    convert_dair_v2x_i(dair_raw, dair, split_file=osp.join(dair_raw, 'split.json'), workers=1,
                       log=_quiet)
    rope_raw = str(base / 'rope_raw')
    gt_r = make_synthetic('rope3d', rope_raw, frames=6, seed=22, val_frames=2, sites=2,
                          verbose=False)
    convert_rope3d(rope_raw, workers=1, log=_quiet)
    return dict(dair=(dair, gt_d), rope3d=(rope_raw, gt_r), base=base)


def _dataset(kind, root, split='train', **kw):
    cls = DairV2XIDataset if kind == 'dair' else Rope3DDataset
    prefix = 'dair_v2x_i' if kind == 'dair' else 'rope3d'
    kw.setdefault('pipeline', LOAD)
    kw.setdefault('filter_empty_gt', False)
    return cls(data_root=root, ann_file=f'{prefix}_infos_{split}.pkl', **kw)


@pytest.mark.parametrize('kind', ['dair', 'rope3d'])
def test_pipeline_results(data, kind):
    root, gt = data[kind]
    ds = _dataset(kind, root)
    assert ds.metainfo['box_type_3d'] == 'Camera' and ds.load_type == 'fov_image_based'
    info = mmengine.load(osp.join(root, ds.ann_file))['data_list']
    for i in range(len(ds)):
        r = ds[i]
        assert isinstance(r['cam2img'], np.ndarray) and r['cam2img'].shape == (4, 4)
        assert r['denorm'].dtype == np.float32 and r['denorm'].shape == (4,)
        assert r['img'].shape == (270, 480, 3) and osp.isfile(r['img_path'])
        boxes = r['gt_bboxes_3d']
        assert type(boxes).__name__ == 'CameraInstance3DBoxes'
        raw = np.array([inst['bbox_3d'] for inst in info[i]['instances']]).reshape(-1, 7)
        n = len(raw)
        # bottom-centre origin: the tensor is the info box, the gravity centre is above it
        np.testing.assert_allclose(boxes.bottom_center.numpy(), raw[:, :3], atol=1e-4)
        np.testing.assert_allclose(boxes.gravity_center.numpy()[:, 1], raw[:, 1] - raw[:, 4] / 2,
                                   atol=1e-4)
        assert r['centers_2d'].shape == (n, 2) and r['depths'].shape == (n,)
        assert r['gt_bboxes'].shape == (n, 4) and r['gt_labels_3d'].dtype == np.int64
        uv, _ = project_points(boxes.gravity_center.numpy(), r['cam2img'])
        np.testing.assert_allclose(r['centers_2d'], uv, atol=1e-2)
        np.testing.assert_allclose(r['depths'], raw[:, 2], atol=1e-4)


@pytest.mark.parametrize('kind', ['dair', 'rope3d'])
def test_round_trip_reproduces_generator(data, kind):
    """Loaded gt_bboxes_3d projected with cam2img vs the generator's rendered 2D boxes
    (unoccluded, untruncated objects), and bottom centres on the generator's ground.

    The cameras are pitched 8-20 deg while objects stand upright on the ground, so the
    yaw-only camera box is tilted w.r.t. the object: its plain projection matches the
    rendered box to ~0.85 IoU; projected with its vertical along the ground normal
    (denorm) it matches to > 0.9 (median).
    """
    root, gt = data[kind]
    plain, aligned, heights = [], [], []
    coarse = ('car', 'van', 'truck', 'bus', 'pedestrian', 'cyclist', 'motorcyclist',
              'tricyclist')
    for split in ('train', 'val'):
        ds = _dataset(kind, root, split)
        for i in range(len(ds)):
            r = ds[i]
            truth = [o for o in gt['frames'][r['frame_id']]['objects'] if o['fine_type'] in coarse]
            boxes = r['gt_bboxes_3d']
            assert len(truth) == len(boxes)
            corners = boxes.corners.numpy()
            for j, o in enumerate(truth):
                heights.append((point_plane_height(boxes.bottom_center.numpy()[j:j + 1],
                                                   r['denorm'])[0], o['ground_z']))
                if o['occluded_state'] or o['truncated_state']:
                    continue
                for store, c in ((plain, corners[j]),
                                 (aligned, ground_aligned_corners(boxes.tensor.numpy()[j:j + 1],
                                                                  r['denorm'])[0])):
                    uv, _ = project_points(c, r['cam2img'])
                    pb = [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]
                    store.append(box_iou_2d([pb], [o['box2d']])[0])
    assert len(aligned) >= 20
    assert np.median(aligned) >= 0.9
    assert 0.75 <= np.median(plain) < np.median(aligned)
    h = np.array(heights)
    np.testing.assert_allclose(h[:, 0], h[:, 1], atol=2e-3)
    assert h[:, 1].std() > 0.02  # the ground is not flat: G alone does not explain it


def test_empty_frames_train_and_test_mode(data, tmp_path):
    root, _ = data['dair']
    info = mmengine.load(osp.join(root, 'dair_v2x_i_infos_train.pkl'))
    info['data_list'][0]['instances'] = []
    mmengine.dump(info, str(tmp_path / 'empty.pkl'))
    ds = DairV2XIDataset(data_root=root, ann_file=str(tmp_path / 'empty.pkl'), pipeline=LOAD,
                         filter_empty_gt=False)
    r = ds[0]
    assert r['gt_bboxes_3d'].tensor.shape == (0, 7)
    assert r['gt_bboxes'].shape == (0, 4) and r['centers_2d'].shape == (0, 2)
    assert r['depths'].shape == (0,) and r['gt_labels_3d'].shape == (0,)
    assert r['gt_bboxes_labels'].shape == (0,)
    ds_t = _dataset('dair', root, 'test', test_mode=True, pipeline=LOAD[:1])
    r = ds_t[0]
    assert r['eval_ann_info']['gt_bboxes_3d'].tensor.shape == (0, 7)
    assert r['img'].shape[:2] == (270, 480)
    ds_v = _dataset('dair', root, 'val', test_mode=True, pipeline=LOAD[:1])
    assert len(ds_v[0]['eval_ann_info']['gt_bboxes_3d']) > 0


def test_missing_and_corrupt_image_named(data, tmp_path):
    root, _ = data['dair']
    info = mmengine.load(osp.join(root, 'dair_v2x_i_infos_train.pkl'))
    bad = copy.deepcopy(info)
    missing = str(tmp_path / 'nope.jpg')
    bad['data_list'][0]['images']['CAM2']['img_path'] = missing
    corrupt = tmp_path / 'corrupt.jpg'
    corrupt.write_bytes(b'\xff\xd8 this is not a jpeg')
    bad['data_list'][1]['images']['CAM2']['img_path'] = str(corrupt)
    mmengine.dump(bad, str(tmp_path / 'bad.pkl'))
    ds = DairV2XIDataset(data_root=root, ann_file=str(tmp_path / 'bad.pkl'), pipeline=LOAD,
                         filter_empty_gt=False)
    with pytest.raises(RuntimeError, match='nope.jpg'):
        ds[0]
    with pytest.raises(RuntimeError, match='corrupt.jpg'):
        ds[1]


def test_bad_info_files(data, tmp_path):
    root, _ = data['dair']
    with pytest.raises(FileNotFoundError, match='missing.pkl'):
        DairV2XIDataset(data_root=root, ann_file='missing.pkl')
    with pytest.raises(ValueError, match='classes'):
        Rope3DDataset(data_root=root, ann_file='dair_v2x_i_infos_train.pkl')
    info = mmengine.load(osp.join(root, 'dair_v2x_i_infos_train.pkl'))
    info['data_list'][2]['denorm'] = [0.0, -1.0, float('nan'), 6.0]
    mmengine.dump(info, str(tmp_path / 'nan.pkl'))
    with pytest.raises(ValueError, match='frame 000002.*denorm'):
        DairV2XIDataset(data_root=root, ann_file=str(tmp_path / 'nan.pkl'))
    (tmp_path / 'junk.pkl').write_bytes(b'not a pickle')
    with pytest.raises(ValueError, match='junk.pkl'):
        DairV2XIDataset(data_root=root, ann_file=str(tmp_path / 'junk.pkl'))
    with pytest.raises(ValueError, match='fov_image_based'):
        DairV2XIDataset(data_root=root, ann_file='dair_v2x_i_infos_train.pkl',
                        load_type='frame_based')


def test_class_subset(data):
    root, _ = data['dair']
    ds = _dataset('dair', root, metainfo=dict(classes=['Car']))
    full = _dataset('dair', root)
    n_car = n_all = 0
    for i in range(len(ds)):
        labels = ds[i]['gt_labels_3d']
        assert set(labels.tolist()) <= {0}
        n_car += len(labels)
        n_all += int((full[i]['gt_labels_3d'] == 0).sum())
    assert n_car == n_all > 0


def test_config_train_pipeline(data):
    """The synthetic base config's full train pipeline (the other transforms included)."""
    from mmdet3d.registry import DATASETS
    from mmengine.config import Config
    root, _ = data['dair']
    cfg = Config.fromfile(osp.join(ROOT, 'configs/_base_/datasets/synthetic_dair_mono3d.py'))
    ds_cfg = cfg.train_dataloader.dataset
    ds_cfg.data_root = root
    ds = DATASETS.build(ds_cfg)
    out = ds[0]
    sample = out['data_samples']
    assert tuple(out['inputs']['img'].shape) == (3, 288, 480)
    assert sample.metainfo['denorm'].shape == (4,)
    assert len(sample.gt_instances_3d.bboxes_3d) > 0
    assert tuple(sample.gt_ground_map.shape) == (4, 18, 30)
    val = DATASETS.build(dict(cfg.val_dataloader.dataset, data_root=root))
    assert tuple(val[0]['inputs']['img'].shape) == (3, 288, 480)


def test_browse_tool(data, tmp_path):
    root, _ = data['dair']
    spec = importlib.util.spec_from_file_location('browse', osp.join(ROOT, 'tools/browse_dataset.py'))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = str(tmp_path / 'vis')
    rc = mod.main([osp.join(ROOT, 'configs/_base_/datasets/synthetic_dair_mono3d.py'), '--out', out,
                   '--num', '2', '--cfg-options', f'train_dataloader.dataset.data_root={root}'])
    assert rc == 0
    img = cv2.imread(osp.join(out, '000000.png'))
    assert img.shape == (288 + 34, 480, 3)
    # boxes and the ground overlay change the picture w.r.t. the plain resized input
    plain = cv2.resize(cv2.imread(osp.join(root, '../dair_raw/image/000000.jpg')), (480, 288))
    assert np.abs(img[34:].astype(int) - plain.astype(int)).mean() > 3


def test_pipeline_runs_with_one_blas_thread(data):
    """prepare_data runs the pipeline with one BLAS thread (monogae.threads), with and
    without the sample cache, and restores the limits afterwards."""
    from threadpoolctl import threadpool_info, threadpool_limits
    from mmcv.transforms import BaseTransform
    from mmdet3d.registry import TRANSFORMS

    seen = []

    def blas():
        return [i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas']

    @TRANSFORMS.register_module(name='_RecordBlasThreads', force=True)
    class _RecordBlasThreads(BaseTransform):
        def transform(self, results):
            seen.append(blas())
            return results

    root, _ = data['dair']
    with threadpool_limits(limits=2, user_api='blas'):
        before = blas()
        if max(before, default=1) < 2:  # e.g. OpenBLAS started with OMP_NUM_THREADS=1
            pytest.skip('no BLAS library that runs more than one thread')
        ds = _dataset('dair', root, pipeline=LOAD + [dict(type='_RecordBlasThreads')])
        ds[0]
        # the cached dataset runs known transforms only: record where it prepares a miss
        ds = _dataset('dair', root, pipeline=LOAD, cache_samples=True)
        prepare = ds._prepare_with

        def recording(pipeline, index):
            seen.append(blas())
            return prepare(pipeline, index)

        ds._prepare_with = recording
        ds[0]
        assert len(seen) == 2 and all(set(s) == {1} for s in seen), seen
        assert blas() == before

"""GenerateGroundPlaneMap and PackMonoGAEInputs on hand-built results, inside Compose."""
import copy

import numpy as np
import pytest
import torch
from mmdet3d.structures import CameraInstance3DBoxes, LiDARInstance3DBoxes
from mmengine.dataset import Compose
from mmengine.registry import DefaultScope

from monogae.ground import equation_map, ground_depth_map, refined_ground_map
from monogae.transforms import GenerateGroundPlaneMap, PackMonoGAEInputs, make_results


@pytest.fixture(autouse=True)
def _mmdet3d_scope():
    # Compose builds 'type=...' through the default scope (mmdet3d's registry)
    with DefaultScope.overwrite_default_scope('mmdet3d'):
        yield


@pytest.fixture
def results():
    return make_results(30, seed=1, bump=0.3)


@pytest.mark.parametrize('mode,channels', [('refined', 4), ('equation', 4), ('depth', 1)])
def test_modes_shapes_and_values(results, mode, channels):
    out = GenerateGroundPlaneMap(mode=mode, stride=16)(copy.deepcopy(results))
    gmap, mask = out['gt_ground_map'], out['gt_ground_mask']
    assert gmap.shape == (32, 58, channels) and gmap.dtype == np.float32
    assert mask.shape == (32, 58) and mask.dtype == bool
    cam, g = results['cam2img'], results['denorm']
    if mode == 'refined':
        ref, _, stats = refined_ground_map(cam, g, results['gt_bboxes_3d'].bottom_center.numpy(),
                                           (512, 928), 16)
        np.testing.assert_array_equal(gmap, ref)
        assert out['ground_map_stats']['accepted_triangles'] == stats['accepted_triangles'] > 10
        assert mask.all()
    elif mode == 'equation':
        np.testing.assert_array_equal(gmap, equation_map(g, (512, 928), 16)[0])
    else:
        depth, dmask = ground_depth_map(cam, g, (512, 928), 16, max_depth=200.0)
        np.testing.assert_array_equal(gmap[..., 0], depth)
        np.testing.assert_array_equal(mask, dmask)
        assert 0 < mask.mean() < 1


def test_pad_shape_preferred_and_list_intrinsics(results):
    r = copy.deepcopy(results)
    r['pad_shape'] = (544, 960)
    r['cam2img'] = results['cam2img'][:3, :3].tolist()
    out = GenerateGroundPlaneMap(mode='equation', stride=32)(r)
    assert out['gt_ground_map'].shape == (17, 30, 4)


@pytest.mark.parametrize('boxes', [None, 'empty'])
def test_missing_or_empty_boxes_give_g(results, boxes):
    r = copy.deepcopy(results)
    if boxes is None:
        del r['gt_bboxes_3d']
    else:
        r['gt_bboxes_3d'] = CameraInstance3DBoxes(torch.zeros((0, 7)))
    out = GenerateGroundPlaneMap()(r)
    np.testing.assert_allclose(out['gt_ground_map'],
                               equation_map(results['denorm'], (512, 928), 16)[0], atol=1e-7)
    assert out['ground_map_stats']['fallback'] == 'too_few_points'


def test_boxes_behind_camera_ignored_and_counted(results):
    t = GenerateGroundPlaneMap()
    ref = t(copy.deepcopy(results))['gt_ground_map']
    r = copy.deepcopy(results)
    behind = torch.tensor([[1.0, 7.0, -12.0, 4, 1.5, 1.8, 0.0], [-2.0, 7.0, -0.5, 4, 1.5, 1.8, 0.]])
    r['gt_bboxes_3d'] = CameraInstance3DBoxes(torch.cat([r['gt_bboxes_3d'].tensor, behind]))
    out = t(r)
    assert out['ground_map_stats']['behind_camera'] == 2
    np.testing.assert_array_equal(out['gt_ground_map'], ref)
    assert t.totals['behind_camera'] == 2 and t.totals['frames'] == 2


@pytest.mark.parametrize('key,value,err,msg', [
    ('denorm', np.zeros(4, np.float32), ValueError, "results\\['denorm'\\].*zero"),
    ('denorm', np.array([np.nan, -1, 0, 5], np.float32), ValueError,
     "results\\['denorm'\\].*non-finite"),
    ('denorm', np.ones(3), ValueError, "results\\['denorm'\\]"),
    ('denorm', None, KeyError, "results\\['denorm'\\].*missing"),
    ('cam2img', np.full((4, 4), np.nan), ValueError, "results\\['cam2img'\\].*non-finite"),
    ('cam2img', None, KeyError, "results\\['cam2img'\\].*missing"),
])
def test_bad_input_names_the_field_and_sample(results, key, value, err, msg):
    r = copy.deepcopy(results)
    r[key] = value
    with pytest.raises(err, match=msg) as info:
        GenerateGroundPlaneMap()(r)
    assert 'sample_idx=7' in str(info.value)


def test_wrong_box_type_is_rejected(results):
    r = copy.deepcopy(results)
    r['gt_bboxes_3d'] = LiDARInstance3DBoxes(torch.zeros((2, 7)))
    with pytest.raises(TypeError, match='CameraInstance3DBoxes'):
        GenerateGroundPlaneMap()(r)


def test_constructor_validation():
    with pytest.raises(ValueError, match='mode'):
        GenerateGroundPlaneMap(mode='planes')
    with pytest.raises(ValueError, match='stride'):
        GenerateGroundPlaneMap(stride=0)
    with pytest.raises(ValueError, match='rasterizer'):
        GenerateGroundPlaneMap(rasterizer='gl')


TRAIN = [
    dict(type='ResizeMono3D', scale=(928, 512), keep_ratio=False),
    dict(type='RandomFlipMono3D', flip_ratio=0.5),
    dict(type='GenerateGroundPlaneMap', mode='refined', stride=16),
    dict(type='PackMonoGAEInputs', keys=['img', 'gt_bboxes', 'gt_bboxes_labels', 'gt_bboxes_3d',
                                         'gt_labels_3d', 'centers_2d', 'depths']),
]


def test_train_pipeline_in_compose_packs_ground_targets():
    r = make_results(25, img_hw=(1024, 1856), seed=2, focal=2000.0)
    r['flip'], r['flip_direction'] = True, 'horizontal'
    out = Compose(TRAIN)(r)
    sample = out['data_samples']
    assert out['inputs']['img'].shape == (3, 512, 928)
    assert sample.gt_ground_map.shape == (4, 32, 58) and sample.gt_ground_map.dtype == torch.float32
    assert sample.gt_ground_mask.shape == (32, 58) and sample.gt_ground_mask.dtype == torch.bool
    meta = sample.metainfo
    for key in ('denorm', 'cam2img', 'ori_cam2img', 'flip', 'flip_direction', 'scale_factor',
                'img_shape', 'ori_shape', 'sample_idx', 'img_path'):
        assert key in meta, key
    assert meta['flip'] is True and meta['flip_direction'] == 'horizontal'
    np.testing.assert_allclose(meta['scale_factor'], (0.5, 0.5))
    np.testing.assert_allclose(meta['ori_cam2img'], make_results(1, (1024, 1856), 2,
                                                                 focal=2000.0)['cam2img'])
    assert meta['cam2img'][0, 0] == 1000.0 and meta['denorm'][0] > 0  # flipped: a -> -a
    assert len(sample.gt_instances_3d.bboxes_3d) == 25
    assert sample.gt_instances_3d.centers_2d.shape == (25, 2)
    assert sample.gt_instances.bboxes.shape == (25, 4)
    # the packed target is the map of the transformed frame
    ref, _, _ = refined_ground_map(meta['cam2img'], meta['denorm'],
                                   sample.gt_instances_3d.bboxes_3d.bottom_center.numpy(),
                                   (512, 928), 16)
    np.testing.assert_array_equal(sample.gt_ground_map.numpy(), ref.transpose(2, 0, 1))


def test_test_pipeline_without_annotations():
    r = make_results(10, img_hw=(1024, 1856), seed=2, focal=2000.0, with_3d=False)
    pipe = Compose([TRAIN[0], TRAIN[2], dict(type='PackMonoGAEInputs', keys=['img'])])
    out = pipe(r)
    sample = out['data_samples']
    np.testing.assert_allclose(sample.gt_ground_map.numpy().transpose(1, 2, 0),
                               equation_map(r['denorm'], (512, 928), 16)[0], atol=1e-7)
    assert 'gt_bboxes_3d' not in sample.gt_instances_3d


def test_pack_validates_and_accepts_ground_keys(results):
    r = GenerateGroundPlaneMap(mode='depth')(copy.deepcopy(results))
    packed = PackMonoGAEInputs(keys=['img', 'gt_ground_map', 'gt_ground_mask'])(r)
    assert packed['data_samples'].gt_ground_map.shape == (1, 32, 58)
    bad = copy.deepcopy(results)
    bad['gt_ground_map'] = np.zeros((32, 58), np.float32)
    with pytest.raises(ValueError, match='gt_ground_map'):
        PackMonoGAEInputs()(bad)


def test_refined_cells_only_masks_the_cells_that_keep_g(results):
    full = GenerateGroundPlaneMap(mode='refined')(copy.deepcopy(results))
    out = GenerateGroundPlaneMap(mode='refined', refined_cells_only=True)(
        copy.deepcopy(results))
    np.testing.assert_array_equal(out['gt_ground_map'], full['gt_ground_map'])
    mask = out['gt_ground_mask']
    g = np.asarray(results['denorm'], np.float64)
    g = g / np.linalg.norm(g[:3])
    keeps_g = np.all(np.isclose(full['gt_ground_map'], g, atol=1e-6), -1)
    # masked out exactly where the map keeps the global plane
    np.testing.assert_array_equal(mask, ~keeps_g)
    assert mask.sum() == out['ground_map_stats']['refined_cells'] > 0
    assert 0 < mask.mean() < 1
    # a frame without boxes has no supervised cell
    r = copy.deepcopy(results)
    del r['gt_bboxes_3d']
    assert not GenerateGroundPlaneMap(refined_cells_only=True)(r)['gt_ground_mask'].any()
    with pytest.raises(ValueError, match='refined_cells_only'):
        GenerateGroundPlaneMap(mode='equation', refined_cells_only=True)

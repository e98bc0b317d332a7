"""cache_samples=True (monogae.datasets.sample_cache): the cached frames are the uncached
pipeline's, under the training loop's per-frame seeds; random transforms are refused."""
import copy
import os.path as osp

import numpy as np
import pytest
import torch
from mmengine.config import Config
from mmengine.registry import init_default_scope

from monogae.datasets import convert_dair_v2x_i
from monogae.datasets.synthetic import make_synthetic
from monogae.engine.loops import ReliableDataset, SeededIndex, sample_seed

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
CONFIG = osp.join(ROOT, 'configs/monogae_r18_synthetic.py')


@pytest.fixture(scope='module')
def root(tmp_path_factory):
    init_default_scope('mmdet3d')
    base = tmp_path_factory.mktemp('cache')
    raw, out = str(base / 'raw'), str(base / 'data')
    make_synthetic('dair-v2x-i', raw, frames=6, seed=5, val_frames=2, sites=2, verbose=False,
                   scale=0.25)
    convert_dair_v2x_i(raw, out, split_file=osp.join(raw, 'split.json'), workers=1,
                       log=lambda *a, **k: None)
    return out + '/'


def _train_dataset(root, **kw):
    from mmdet3d.registry import DATASETS
    cfg = Config.fromfile(CONFIG)
    ds_cfg = copy.deepcopy(cfg.train_dataloader.dataset)
    ds_cfg.data_root = root
    ds_cfg.update(kw)
    return ReliableDataset(DATASETS.build(ds_cfg)), cfg


def _tensors(sample):
    """Every tensor of a packed sample, by name (image, GT instances, ground maps)."""
    out = {'img': sample['inputs']['img']}
    ds = sample['data_samples']
    for group in ('gt_instances_3d', 'gt_instances'):
        inst = getattr(ds, group)
        for k in inst.keys():
            v = inst.get(k)
            out[f'{group}.{k}'] = getattr(v, 'tensor', v)
    for k in ('gt_ground_map', 'gt_ground_mask', 'ground_prior_map'):
        if k in ds:
            out[k] = torch.as_tensor(np.asarray(ds.get(k)))
    return out


def test_cached_frames_are_the_uncached_pipelines(root):
    plain, cfg = _train_dataset(root, cache_samples=False)
    cached, _ = _train_dataset(root, cache_samples=True)
    assert cfg.train_dataloader.dataset.cache_samples is True  # the main job's config
    assert cfg.train_dataloader.num_workers == 0
    cache = cached.sample_cache
    n = len(plain)
    flips = []
    for epoch in range(4):
        for i in range(n):
            idx = SeededIndex(i, sample_seed(0, epoch, i))
            a, b = plain[idx], cached[idx]
            assert a['data_samples'].flip == b['data_samples'].flip
            for key in ('cam2img', 'denorm'):
                assert np.array_equal(a['data_samples'].metainfo[key],
                                      b['data_samples'].metainfo[key]), key
            ta, tb = _tensors(a), _tensors(b)
            assert ta.keys() == tb.keys() and 'ground_prior_map' in ta
            for k in ta:
                assert torch.equal(ta[k], tb[k]), k
            flips.append(bool(b['data_samples'].flip))
    assert 0 < sum(flips) < len(flips)  # both variants were drawn and compared
    assert cache.misses == cache.num_cached <= 2 * n
    assert cache.hits == 4 * n - cache.misses > 0
    assert cache.cached_bytes > cache.num_cached * 3 * 192 * 320  # at least the images


def test_a_returned_frame_is_a_copy(root):
    cached, _ = _train_dataset(root, cache_samples=True)
    idx = SeededIndex(0, 123)
    first = cached[idx]
    first['inputs']['img'].zero_()
    first['data_samples'].gt_instances_3d.labels_3d += 7
    again = cached[idx]
    assert again['inputs']['img'].abs().sum() > 0
    assert int(again['data_samples'].gt_instances_3d.labels_3d.max()) < 3
    assert cached.sample_cache.hits == 1


def test_random_transforms_are_refused(root):
    cfg = Config.fromfile(CONFIG)
    pipeline = copy.deepcopy(cfg.train_dataloader.dataset.pipeline)
    shifted = pipeline[:4] + [dict(type='RandomShiftMono3D', max_shift=(8, 4))] + pipeline[4:]
    with pytest.raises(ValueError, match='RandomShiftMono3D is not known to be deterministic'):
        _train_dataset(root, cache_samples=True, pipeline=shifted)
    two_flips = pipeline[:4] + [dict(type='RandomFlipMono3D', flip_ratio=0.5)] + pipeline[4:]
    with pytest.raises(ValueError, match='one RandomFlipMono3D, the pipeline has 2'):
        _train_dataset(root, cache_samples=True, pipeline=two_flips)
    # without the cache the same pipelines build (the check is the cache's)
    _train_dataset(root, cache_samples=False, pipeline=shifted)


def test_no_flip_pipeline_caches_one_output_per_frame(root):
    cfg = Config.fromfile(CONFIG)
    pipeline = [t for t in copy.deepcopy(cfg.train_dataloader.dataset.pipeline)
                if t['type'] != 'RandomFlipMono3D']
    cached, _ = _train_dataset(root, cache_samples=True, pipeline=pipeline)
    for epoch in range(2):
        for i in range(len(cached)):
            sample = cached[SeededIndex(i, sample_seed(1, epoch, i))]['data_samples']
            assert not sample.metainfo.get('flip', False)
    assert cached.sample_cache.num_cached == len(cached)
    assert cached.sample_cache.hits == len(cached)


def test_a_transform_changed_in_place_empties_the_cache(root):
    """ProgressiveResizeHook sets a new scale on the pipeline's ResizeMono3D: the cached
    frames of the old scale are dropped, the new ones have the new size."""
    cached, _ = _train_dataset(root, cache_samples=True)
    idx = SeededIndex(1, 5)
    assert tuple(cached[idx]['inputs']['img'].shape[1:]) == (192, 320)
    resize = [t for t in cached.pipeline.transforms if type(t).__name__ == 'ResizeMono3D']
    assert len(resize) == 1
    resize[0].scale = (256, 160)
    assert tuple(cached[idx]['inputs']['img'].shape[1:]) == (160, 256)
    assert cached.sample_cache.clears == 1 and cached.sample_cache.num_cached == 1
    assert tuple(cached[idx]['inputs']['img'].shape[1:]) == (160, 256)
    assert cached.sample_cache.hits == 1

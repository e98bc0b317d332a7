"""ProgressiveResizeHook: the training input size per epoch, workers included."""
import logging

import numpy as np
import pytest
import torch
from mmcv.transforms import Compose
from mmdet3d.registry import TRANSFORMS

import monogae  # noqa: F401  (registers the transforms)
from monogae.engine import ProgressiveResizeHook


class _Frames(torch.utils.data.Dataset):
    """Frames of 480x270 through a real ResizeMono3D pipeline; returns the (H, W)."""

    def __init__(self, scale):
        self.pipeline = Compose([TRANSFORMS.build(
            dict(type='ResizeMono3D', scale=scale, keep_ratio=False))])

    def __len__(self):
        return 4

    def __getitem__(self, i):
        cam2img = np.array([[400.0, 0, 240, 0], [0, 400.0, 135, 0], [0, 0, 1, 0]])
        out = self.pipeline(dict(img=np.zeros((270, 480, 3), np.uint8), cam2img=cam2img))
        # the camera follows the image: fx scales with the width
        return torch.tensor([*out['img'].shape[:2], out['cam2img'][0][0]])


class _Wrapper:
    """A dataset wrapper (as the reliable loop's) with the real dataset inside."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        return self.dataset[i]


class _Runner:
    def __init__(self, loader, max_epochs):
        self.train_dataloader, self.max_epochs, self.epoch = loader, max_epochs, 0
        self.logger = logging.getLogger('test_progressive_resize')


def test_scale_per_epoch():
    hook = ProgressiveResizeHook([(224, 128), (256, 160), (320, 192)], [0, 0.25, 0.5])
    got = [hook.scale_at(e, 12) for e in range(12)]
    assert got == [(224, 128)] * 3 + [(256, 160)] * 3 + [(320, 192)] * 6


@pytest.mark.parametrize('workers', [0, 1])
def test_training_input_follows_the_epoch(workers):
    """The frames a (persistent) worker makes change size at the switch epoch; the
    camera is scaled with them."""
    ds = _Wrapper(_Frames(scale=(320, 192)))
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=workers,
                                         persistent_workers=workers > 0)
    hook = ProgressiveResizeHook([(224, 128), (320, 192)], [0, 0.5])
    runner = _Runner(loader, max_epochs=4)
    seen = []
    for epoch in range(4):
        runner.epoch = epoch
        hook.before_train_epoch(runner)
        seen.append({tuple(round(v, 3) for v in r.tolist()) for b in loader for r in b})
    small = {(128.0, 224.0, round(400.0 * 224 / 480, 3))}
    full = {(192.0, 320.0, round(400.0 * 320 / 480, 3))}
    assert [s == small for s in seen[:2]] == [True, True], seen
    assert [s == full for s in seen[2:]] == [True, True], seen


def test_resume_starts_at_the_epochs_scale():
    """A run resumed in the second phase (a new hook) trains at the second scale."""
    ds = _Frames(scale=(320, 192))
    loader = torch.utils.data.DataLoader(ds, batch_size=4)
    hook = ProgressiveResizeHook([(224, 128), (320, 192)], [0, 0.5])
    runner = _Runner(loader, max_epochs=4)
    runner.epoch = 3
    ds.pipeline.transforms[0].scale = (1, 1)  # whatever the config had
    hook.before_train_epoch(runner)
    assert next(iter(loader))[0].tolist()[:2] == [192, 320]


@pytest.mark.parametrize('kwargs', [
    dict(scales=[(224, 128)], switch_at=[0.0, 0.5]),
    dict(scales=[(224, 128), (320, 192)], switch_at=[0.1, 0.5]),
    dict(scales=[(224, 128), (320, 192)], switch_at=[0.0, 1.0]),
    dict(scales=[(224, 128), (320, 192)], switch_at=[0.0, 0.0]),
    dict(scales=[(0, 128), (320, 192)], switch_at=[0.0, 0.5]),
])
def test_bad_settings(kwargs):
    with pytest.raises(ValueError, match='ProgressiveResizeHook'):
        ProgressiveResizeHook(**kwargs)


def test_pipeline_without_resize():
    ds = _Frames(scale=(320, 192))
    ds.pipeline = Compose([])
    runner = _Runner(torch.utils.data.DataLoader(ds), max_epochs=2)
    with pytest.raises(KeyError, match='no ResizeMono3D'):
        ProgressiveResizeHook([(224, 128), (320, 192)], [0, 0.5]).before_train_epoch(runner)

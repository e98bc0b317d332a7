"""Fake, geometrically consistent MonoGAE batches for unit tests and benchmarks.

``make_fake_batch`` builds what ``PackMonoGAEInputs`` + the data loader would give:
``{'inputs': {'img': [uint8 (3, H, W), ...]}, 'data_samples': [Det3DDataSample]}``
with ``gt_instances_3d`` (bottom-centre ``CameraInstance3DBoxes``, ``labels_3d``,
``centers_2d`` = projected gravity centres, ``depths``), ``gt_instances`` (2D boxes
from the projected corners, clipped to the image), ``gt_ground_map`` (4 or 1, Hg, Wg)
and ``gt_ground_mask`` at stride 16 of the padded input, ``ground_prior_map`` (4, Hg, Wg:
the flat ground plane in every cell), and the metainfo keys of the
data interface (``cam2img``, ``ori_cam2img``, ``flip``, ``scale_factor``, ...).
The scene is a roadside camera ``cam_height`` metres above a flat ground plane
``(0, -1, 0, cam_height)``; objects stand on it.
"""
import math
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from mmdet3d.structures import CameraInstance3DBoxes, Det3DDataSample, points_cam2img
from mmengine.structures import InstanceData

__all__ = ['make_fake_batch', 'fake_cam2img', 'ground_branch_outputs', 'build_seeded',
           'train_losses', 'extra_query_losses', 'assert_same_test_outputs']

_SIZES = [(4.2, 1.6, 1.8), (0.8, 1.75, 0.7), (1.8, 1.7, 0.6), (9.0, 3.0, 2.5)]


def fake_cam2img(h: int, w: int) -> np.ndarray:
    """4x4 intrinsics of an ``h x w`` image (focal = width, principal point centred)."""
    k = np.eye(4, dtype=np.float64)
    k[0, 0] = k[1, 1] = float(w)
    k[0, 2], k[1, 2] = w / 2.0, h / 2.0
    return k


def _ground_map(h: int, w: int, cam2img: np.ndarray, cam_height: float, mode: str,
                stride: int = 16):
    hg, wg = int(math.ceil(h / stride)), int(math.ceil(w / stride))
    if mode == 'depth':
        # depth of the plane y = cam_height along the ray of each cell centre
        v = (np.arange(hg) + 0.5) * stride
        fy, cy = cam2img[1, 1], cam2img[1, 2]
        ray_y = (v - cy) / fy  # y per unit z
        depth = np.where(ray_y > 1e-3, cam_height / np.maximum(ray_y, 1e-3), 0.0)
        gmap = np.repeat(depth[:, None], wg, 1)[None].astype(np.float32)
        mask = np.repeat((ray_y > 1e-3)[:, None], wg, 1)
    else:
        gmap = np.zeros((4, hg, wg), np.float32)
        gmap[1], gmap[3] = -1.0, cam_height
        mask = np.ones((hg, wg), bool)
        mask[:max(1, hg // 4)] = False  # sky rows carry no target
    return torch.from_numpy(gmap), torch.from_numpy(mask)


def make_fake_batch(batch_size: int = 2, img_shape: Sequence[int] = (128, 224),
                    num_objects: Sequence[int] = (3, 0), num_classes: int = 3,
                    ground_repr: str = 'refined', cam_height: float = 6.0,
                    seed: int = 0, flip: Optional[Sequence[bool]] = None,
                    depth_range=(8.0, 40.0)) -> Dict:
    """A batch of ``batch_size`` fake frames (see the module docstring).

    ``num_objects[i % len(num_objects)]`` objects in frame i (0 gives an empty frame).
    ``flip`` only sets ``metainfo['flip']`` (the geometry is generated directly in the
    frame of the network input).
    """
    rng = np.random.RandomState(seed)
    h, w = int(img_shape[0]), int(img_shape[1])
    cam2img = fake_cam2img(h, w)
    imgs, samples = [], []
    for i in range(batch_size):
        n = int(num_objects[i % len(num_objects)])
        boxes, labels, c2d, deps, b2d = [], [], [], [], []
        tries = 0
        while len(boxes) < n and tries < 1000:
            tries += 1
            z = rng.uniform(*depth_range)
            x = rng.uniform(-0.35, 0.35) * z
            label = int(rng.randint(num_classes))
            l, hh, ww = _SIZES[label % len(_SIZES)]
            ry = rng.uniform(-math.pi, math.pi)
            box = CameraInstance3DBoxes(torch.tensor([[x, cam_height, z, l, hh, ww, ry]],
                                                     dtype=torch.float32))
            grav = box.gravity_center
            uvd = points_cam2img(grav, torch.as_tensor(cam2img, dtype=torch.float32),
                                 with_depth=True)
            u, v = float(uvd[0, 0]), float(uvd[0, 1])
            if not (4 <= u <= w - 4 and 4 <= v <= h - 4):
                continue
            corners = points_cam2img(box.corners.reshape(-1, 3),
                                     torch.as_tensor(cam2img, dtype=torch.float32))
            x1, y1 = corners.min(0).values.tolist()
            x2, y2 = corners.max(0).values.tolist()
            x1, x2 = max(0.0, x1), min(float(w), x2)
            y1, y2 = max(0.0, y1), min(float(h), y2)
            if x2 - x1 < 2 or y2 - y1 < 2:
                continue
            boxes.append(box.tensor[0])
            labels.append(label)
            c2d.append([u, v])
            deps.append(float(grav[0, 2]))
            b2d.append([x1, y1, x2, y2])
        ds = Det3DDataSample()
        g3 = InstanceData()
        g3.bboxes_3d = CameraInstance3DBoxes(torch.stack(boxes) if boxes else
                                             torch.zeros(0, 7))
        g3.labels_3d = torch.tensor(labels, dtype=torch.long)
        g3.centers_2d = torch.tensor(c2d, dtype=torch.float32).reshape(-1, 2)
        g3.depths = torch.tensor(deps, dtype=torch.float32)
        g2 = InstanceData()
        g2.bboxes = torch.tensor(b2d, dtype=torch.float32).reshape(-1, 4)
        g2.labels = g3.labels_3d.clone()
        ds.gt_instances_3d = g3
        ds.gt_instances = g2
        pad_h, pad_w = int(math.ceil(h / 32) * 32), int(math.ceil(w / 32) * 32)
        gmap, gmask = _ground_map(pad_h, pad_w, cam2img, cam_height, ground_repr)
        ds.gt_ground_map = gmap
        ds.gt_ground_mask = gmask
        # the camera ground prior of a flat ground: the plane in every stride-16 cell
        ds.ground_prior_map = torch.tensor([0.0, -1.0, 0.0, cam_height])[:, None, None].repeat(
            1, int(math.ceil(pad_h / 16)), int(math.ceil(pad_w / 16)))
        ds.set_metainfo(dict(
            sample_idx=i, img_path=f'fake_{i}.jpg', cam2img=cam2img.tolist(),
            ori_cam2img=cam2img.tolist(), img_shape=(h, w), ori_shape=(h, w),
            scale_factor=(1.0, 1.0), flip=bool(flip[i]) if flip is not None else False,
            denorm=[0.0, -1.0, 0.0, cam_height], box_type_3d=CameraInstance3DBoxes))
        # a road-like image: grey gradient plus darker boxes where objects are
        img = np.full((3, h, w), 90, np.uint8)
        img[:, h // 2:] = 120
        for (x1, y1, x2, y2), lab in zip(b2d, labels):
            img[:, int(y1):int(y2), int(x1):int(x2)] = 30 + 60 * lab
        imgs.append(torch.from_numpy(img))
        samples.append(ds)
    return dict(inputs=dict(img=imgs), data_samples=samples)


def ground_branch_outputs(model, batch: Dict) -> Tuple[Dict, tuple, Optional[torch.Tensor],
                                                       torch.Tensor]:
    """Eval-mode ground branch of ``model`` on ``batch`` (not modified): ``(data, feats,
    prior, ground_map)`` -- the preprocessed batch, the neck features, the model's
    ground prior (``ground_prior_planes``) and the predicted plane map."""
    import copy
    model.eval()
    data = model.data_preprocessor(copy.deepcopy(batch), False)
    with torch.no_grad():
        feats = model.extract_feat(data['inputs'])
        prior = model.ground_prior_planes(data['data_samples'], feats[0])
        gmap = model.forward_ground(feats, prior=prior)['ground_map']
    return data, feats, prior, gmap


def build_seeded(model_cfg, seed: int = 0):
    """``MODELS.build(model_cfg)`` with ``init_weights()`` after ``torch.manual_seed``
    (two builds of one config and seed hold the same weights)."""
    from mmdet3d.registry import MODELS
    torch.manual_seed(seed)
    model = MODELS.build(model_cfg)
    model.init_weights()
    return model


def train_losses(model, batch: Dict) -> Dict[str, torch.Tensor]:
    """Training-mode losses of ``model`` on a copy of ``batch``."""
    import copy
    model.train()
    data = model.data_preprocessor(copy.deepcopy(batch), True)
    return model.loss(data['inputs'], data['data_samples'])


def extra_query_losses(base, variant, batch: Dict, tag: str) -> Dict[str, torch.Tensor]:
    """Training losses of ``variant`` (``base`` with extra training queries appended
    after the selected ones, e.g. denoising or a one-to-many set), loaded with
    ``base``'s weights, checked against ``base``'s: every loss of ``base`` is the same
    (the extra queries are hidden from the selected ones in self-attention and every
    other layer is per query), every other loss is a ``{tag}.loss_*`` term, and their
    sum trains the decoder's self-attention.  Returns ``variant``'s losses."""
    variant.load_state_dict(base.state_dict())
    torch.manual_seed(1)
    ref = train_losses(base, batch)
    torch.manual_seed(1)
    got = train_losses(variant, batch)
    for k, v in ref.items():
        assert torch.allclose(got[k], v, rtol=1e-4, atol=1e-5), (k, got[k], v)
    extra = sorted(set(got) - set(ref))
    assert extra and all(f'{tag}.loss_' in k for k in extra), extra
    variant.zero_grad()
    sum(v for k, v in got.items() if f'{tag}.' in k).backward()
    g = variant.decoder.layers[0].self_attn.attn.in_proj_weight.grad
    assert g is not None and g.abs().sum() > 0
    return got


def assert_same_test_outputs(base, variant, batch: Dict) -> None:
    """``variant`` loaded with ``base``'s weights gives ``base``'s raw test-time
    outputs (``_forward``) on ``batch``: an option that only adds training queries or
    losses leaves inference as it is."""
    import copy
    variant.load_state_dict(base.state_dict())
    outs = []
    for m in (base, variant):
        m.eval()
        with torch.no_grad():
            data = m.data_preprocessor(copy.deepcopy(batch), False)
            outs.append(m._forward(data['inputs'], data['data_samples']))
    for k, v in outs[0].items():
        if torch.is_tensor(v):
            assert v.shape == outs[1][k].shape and torch.allclose(v, outs[1][k]), k

"""Flip test-time augmentation (monogae.models.tta): the views' pipeline, the merge of
their predictions, the wrapped detector."""
import copy
import math
import os.path as osp

import numpy as np
import pytest
import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import CameraInstance3DBoxes
from mmengine import Config
from mmengine.dataset import Compose, pseudo_collate
from mmengine.registry import DefaultScope
from mmengine.structures import InstanceData

import monogae  # noqa: F401
from monogae.models.testing import make_fake_batch
from monogae.models.tta import (MonoGAETTAModel, flip_tta_config, flip_tta_pipeline,
                                merge_views)
from monogae.transforms import make_results

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
SMALL_CFG = osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py')
DENORM_CFG = osp.join(ROOT, 'configs', 'experiments', 'r18_synthetic_denorm_prior.py')


def _views(boxes, scores, labels, b2d, **fields):
    p3 = InstanceData(bboxes_3d=CameraInstance3DBoxes(torch.tensor(boxes, dtype=torch.float32),
                                                      origin=(0.5, 1.0, 0.5)),
                      scores_3d=torch.tensor(scores), labels_3d=torch.tensor(labels),
                      cls_scores=torch.tensor(scores))
    for k, v in fields.items():
        setattr(p3, k, torch.tensor(v))
    p2 = InstanceData(bboxes=torch.tensor(b2d, dtype=torch.float32),
                      scores=torch.tensor(scores), labels=torch.tensor(labels))
    return p3, p2


def test_flip_tta_pipeline_puts_the_views_before_the_prior_and_packing():
    cfg = Config.fromfile(DENORM_CFG)  # no camera ground prior
    steps = flip_tta_pipeline(cfg.test_pipeline)
    assert [s['type'] for s in steps[:-1]] == [s['type'] for s in cfg.test_pipeline[:-1]]
    tta = steps[-1]
    assert tta['type'] == 'mmcv.TestTimeAug'
    assert [v['flip_ratio'] for v in tta['transforms'][0]] == [0.0, 1.0]
    assert tta['transforms'][1][0]['type'] == 'PackMonoGAEInputs'
    # the camera ground prior must see the flipped image: it follows the views
    cp = Config.fromfile(SMALL_CFG)
    steps = flip_tta_pipeline(cp.test_pipeline)
    assert [t[0]['type'] for t in steps[-1]['transforms'][1:]] == \
        ['GenerateCameraGroundPrior', 'PackMonoGAEInputs']
    assert 'GenerateCameraGroundPrior' not in [s['type'] for s in steps[:-1]]
    with pytest.raises(ValueError, match='PackMonoGAEInputs'):
        flip_tta_pipeline([dict(type='LoadImageFromFileMono3D')])
    with pytest.raises(ValueError, match='flips already'):
        flip_tta_pipeline([dict(type='RandomFlipMono3D'), dict(type='PackMonoGAEInputs')])


def test_flip_tta_pipeline_yields_the_image_and_its_mirror_image():
    """Run through the registries: view 0 is the input, view 1 its mirror image with
    the camera (cx -> W - cx) and the calibrated plane (a -> -a) flipped."""
    cfg = Config.fromfile(SMALL_CFG)
    steps = [s for s in flip_tta_pipeline(cfg.test_pipeline)
             if s['type'] != 'LoadImageFromFileMono3D']
    r = make_results(5, img_hw=(96, 160), seed=1, with_3d=False)
    r['denorm'] = np.array([0.05, -0.99, 0.1, 6.0], dtype=np.float32)
    r['ground_points'] = np.zeros((0, 3), np.float32)  # prior: the calibrated plane
    with DefaultScope.overwrite_default_scope('mmdet3d'):
        out = Compose(steps)(copy.deepcopy(r))
    assert len(out['inputs']) == 2 and len(out['data_samples']) == 2
    a, b = (v['img'] for v in out['inputs'])
    torch.testing.assert_close(b, a.flip(-1))
    ma, mb = out['data_samples'][0].metainfo, out['data_samples'][1].metainfo
    assert not ma['flip'] and mb['flip']
    w = a.shape[-1]
    ca, cb = np.asarray(ma['cam2img']), np.asarray(mb['cam2img'])
    assert cb[0, 2] == pytest.approx(w - ca[0, 2])
    pa, pb = (np.asarray(m['denorm'], dtype=np.float64) for m in (ma, mb))
    pa, pb = pa / np.linalg.norm(pa[:3]), pb / np.linalg.norm(pb[:3])
    np.testing.assert_allclose(pb, pa * np.array([-1.0, 1, 1, 1]), atol=1e-6)


def test_merge_views_averages_matches_and_halves_unmatched_scores():
    # view 0: a car matched in view 1, a car only view 0 finds
    ref = _views([[1.0, 6.0, 30.0, 4.0, 1.5, 1.8, 0.2], [8.0, 6.0, 50.0, 4.0, 1.5, 1.8, 1.0]],
                 [0.8, 0.6], [0, 0], [[100, 100, 140, 130], [300, 90, 320, 105]],
                 depth_ground=[30.5, float('nan')])
    # view 1: the match (slightly moved, heading 0.4), a pedestrian only it finds
    oth = _views([[1.2, 6.0, 31.0, 4.2, 1.5, 1.8, 0.4], [-5.0, 6.0, 20.0, 0.8, 1.7, 0.6, 0.0]],
                 [0.6, 0.5], [0, 1], [[102, 101, 141, 131], [50, 80, 60, 120]],
                 depth_ground=[31.5, 20.0])
    p3, p2 = merge_views([ref[0], oth[0]], [ref[1], oth[1]], iou_thr=0.5)
    assert len(p3) == 3 and len(p2) == 3
    t = p3.bboxes_3d.tensor
    torch.testing.assert_close(p3.scores_3d, torch.tensor([0.7, 0.3, 0.25]))
    torch.testing.assert_close(t[0, :6], torch.tensor([1.1, 6.0, 30.5, 4.1, 1.5, 1.8]))
    assert float(t[0, 6]) == pytest.approx(0.3, abs=1e-5)
    torch.testing.assert_close(p2.bboxes[0], torch.tensor([101.0, 100.5, 140.5, 130.5]))
    torch.testing.assert_close(t[1], torch.tensor([8.0, 6.0, 50.0, 4.0, 1.5, 1.8, 1.0]))
    assert p3.labels_3d.tolist() == [0, 0, 1] and p2.labels.tolist() == [0, 0, 1]
    assert float(p3.depth_ground[0]) == pytest.approx(31.0)
    assert math.isnan(float(p3.depth_ground[1]))  # a NaN candidate stays NaN
    torch.testing.assert_close(p3.cls_scores, p3.scores_3d)
    # a front/back flip between the views is not averaged: the first view's heading
    turned = _views([[1.2, 6.0, 31.0, 4.2, 1.5, 1.8, 0.2 - 3.0]], [0.6], [0],
                    [[102, 101, 141, 131]])
    p3, _ = merge_views([ref[0], turned[0]], [ref[1], turned[1]])
    assert float(p3.bboxes_3d.tensor[0, 6]) == pytest.approx(0.2, abs=1e-5)
    # another class does not match; no prediction in the first view
    other_cls = _views([[1.0, 6.0, 30.0, 4.0, 1.5, 1.8, 0.2]], [0.9], [2],
                       [[100, 100, 140, 130]])
    p3, _ = merge_views([ref[0], other_cls[0]], [ref[1], other_cls[1]])
    assert len(p3) == 3
    empty = _views(np.zeros((0, 7)), [], [], np.zeros((0, 4)))
    p3, p2 = merge_views([empty[0], oth[0]], [empty[1], oth[1]])
    torch.testing.assert_close(p3.scores_3d, torch.tensor([0.3, 0.25]))
    with pytest.raises(ValueError, match='views'):
        merge_views([ref[0]], [])


def test_tta_model_of_two_identical_views_is_the_detector_itself():
    """Two copies of the same (unflipped) view: every prediction matches its copy, the
    merge returns the detector's own boxes and scores; the config helper wraps the
    model and the test pipeline, and a wrong IoU is refused."""
    cfg = Config.fromfile(SMALL_CFG)
    model_cfg = copy.deepcopy(cfg.model)
    model_cfg.backbone.init_cfg = None
    model_cfg.test_cfg.update(score_thr=0.0, max_per_img=10)
    torch.manual_seed(0)
    with DefaultScope.overwrite_default_scope('mmdet3d'):
        det = MODELS.build(model_cfg)
        det.init_weights()
        det.eval()
        batch = make_fake_batch(2, (64, 128), num_objects=(2, 1), seed=2)
        with torch.no_grad():
            own = det.test_step(copy.deepcopy(batch))
        tta = MonoGAETTAModel(module=det).eval()
        views = dict(inputs=[copy.deepcopy(batch['inputs']), copy.deepcopy(batch['inputs'])],
                     data_samples=[copy.deepcopy(batch['data_samples']),
                                   copy.deepcopy(batch['data_samples'])])
        with torch.no_grad():
            merged = tta.test_step(views)
    assert len(merged) == 2
    for a, m in zip(own, merged):
        pa, pm = a.pred_instances_3d, m.pred_instances_3d
        assert len(pa) > 0 and len(pm) == len(pa)
        order = torch.argsort(pa.scores_3d, descending=True)
        torch.testing.assert_close(pm.scores_3d, pa.scores_3d[order])
        torch.testing.assert_close(pm.bboxes_3d.tensor, pa.bboxes_3d.tensor[order])
    wrapped = flip_tta_config(copy.deepcopy(cfg))
    assert wrapped.model.type == 'MonoGAETTAModel'
    assert wrapped.model.module.type == 'MonoGAE'
    assert wrapped.test_dataloader.dataset.pipeline[-1]['type'] == 'mmcv.TestTimeAug'
    assert flip_tta_config(wrapped).model.module.type == 'MonoGAE'  # idempotent
    with pytest.raises(ValueError, match='iou_thr'):
        MonoGAETTAModel(module=det, iou_thr=0.0)


def _test_tool():
    """tools/test.py as a module (its functions, without running an evaluation)."""
    from test_eval_metric import load_tool
    return load_tool('test')


def test_also_tta_evaluates_flip_tta_second_without_pictures(tmp_path):
    """``tools/test.py --also-tta``: the second evaluation of the same checkpoint is the
    flip TTA one, in its own work dir, with its own metrics file and no pictures."""
    tool = _test_tool()
    args = tool.parse_args([SMALL_CFG, 'x.pth', '--work-dir', str(tmp_path / 'test'),
                            '--show-dir', str(tmp_path / 'vis'), '--also-tta',
                            '--metrics-json', 'plain.json', '--tta-metrics-json', 'tta.json'])
    tta = tool.tta_evaluation_args(args, str(tmp_path / 'test') + '/')
    assert tta.tta and not tta.also_tta and tta.show_dir is None and not tta.show
    assert tta.work_dir == str(tmp_path / 'test_tta') and tta.metrics_json == 'tta.json'
    assert tta.checkpoint == args.checkpoint and tta.config == args.config
    # the plain evaluation's arguments are left as they were
    assert not args.tta and args.show_dir == str(tmp_path / 'vis')
    assert args.metrics_json == 'plain.json'
    named = tool.parse_args([SMALL_CFG, 'x.pth', '--also-tta', '--tta-work-dir', 'w'])
    assert tool.tta_evaluation_args(named, 'anything').work_dir == 'w'


@pytest.mark.parametrize('argv', [['--also-tta', '--tta'], ['--also-tta', '--robustness'],
                                  ['--tta-metrics-json', 'a.json'], ['--tta-work-dir', 'w']])
def test_also_tta_refuses_arguments_it_cannot_honour(argv):
    tool = _test_tool()
    with pytest.raises(SystemExit):
        tool.parse_args([SMALL_CFG, 'x.pth'] + argv)


def test_every_evaluation_runs_without_persistent_loader_workers(tmp_path):
    """tools/test.py's test loader is one-pass (a persistent worker of the first of two
    evaluations in one process waited out the loader's 5-s shutdown timeout): the plain,
    the ``--also-tta`` and the robustness evaluations alike."""
    tool = _test_tool()
    ckpt = tmp_path / 'x.pth'
    torch.save({'state_dict': {}, 'meta': {}}, str(ckpt))
    base = [SMALL_CFG, str(ckpt), '--work-dir', str(tmp_path / 'test')]
    src = Config.fromfile(SMALL_CFG)
    assert src.test_dataloader.num_workers > 0  # the case that matters
    plain = tool.build_config(tool.parse_args(base))
    args = tool.parse_args(base + ['--also-tta'])
    first = tool.build_config(args)
    second = tool.build_config(tool.tta_evaluation_args(args, first.work_dir))
    robust = tool.build_config(tool.parse_args(base + ['--robustness']))
    for cfg in (plain, first, second, robust):
        assert cfg.test_dataloader.persistent_workers is False
    assert second.model.type == 'MonoGAETTAModel' and first.model.type != 'MonoGAETTAModel'

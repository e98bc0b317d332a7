#!/usr/bin/env python
"""Error analysis of a checkpoint (issue 13): per class and distance bin, the errors of
the matched predictions, and MonoDLE's oracle table.

    python tools/analyze_errors.py CONFIG CHECKPOINT [--json OUT] [--max-frames N]
        [--match-iou 0.5] [--level all|easy|moderate|hard] [--device cpu|cuda]
        [--cfg-options k=v ...]

Runs the model over the config's test dataloader (``model.test_step``), reads the
ground truth of the test evaluator's ``ann_file`` (same classes, IoU thresholds,
difficulty levels and protocol as the evaluator, ``RoadsideKittiMetric`` or
``Rope3DMetric``), matches predictions to GT per class (2D IoU >= 0.5, greedy by
score) and prints

* per class x distance bin (0-30, 30-60, 60-90, > 90 m and all): GT, matched,
  unmatched GT, recall, unmatched predictions, depth error (median |dz| m and %,
  median signed error), size errors, heading error (plain and modulo 180 deg: median
  and fraction > 30 deg), projected-centre error (px) and each depth candidate's
  errors (``pred_instances_3d`` fields ``depth_*`` except ``depth_log_var``), the 2D
  boxes' edge errors (px) and the depth error budget of the ground-plane depth (the
  parts that the centre's v error and the height error explain, linearised with each
  frame's calibrated plane ``denorm``);
* the oracle table: AP3D / APBEV |R40 moderate when the matched predictions take the
  GT's depth, projected centre, size, heading, and all of them; below it, without any
  GT, the AP when every prediction takes one of its depth candidates as its depth
  (which candidate the fused depth should follow); and what a matched prediction
  needs to count (the share above the 3D IoU threshold by depth error, the AUROC of
  the score).

``--json`` writes the same (layout: :func:`monogae.evaluation.error_analysis.analyze`,
plus ``config``, ``checkpoint``, ``ann_file``).  The analysis itself is
:mod:`monogae.evaluation.error_analysis`.
"""
import argparse
import copy
import os
import os.path as osp
import sys
import time

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')  # see tools/test.py
sys.path.insert(0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects', 'MonoGAE'))

from mmengine.config import DictAction  # noqa: E402

__all__ = ['build_parser', 'run', 'main']

_METRICS = ('RoadsideKittiMetric', 'Rope3DMetric')


def build_parser():
    p = argparse.ArgumentParser(
        description='Error analysis of a MonoGAE checkpoint: errors per class and '
        'distance bin, and the oracle table (AP3D|R40 moderate with GT values).')
    p.add_argument('config', help='config file')
    p.add_argument('checkpoint', help='checkpoint file')
    p.add_argument('--json', default=None, help='write the results to this JSON file')
    p.add_argument('--max-frames', type=int, default=None,
                   help='analyse only the first N frames of the test set')
    p.add_argument('--match-iou', type=float, default=0.5,
                   help='2D IoU of the prediction-GT matching (default 0.5)')
    p.add_argument('--level', default='all',
                   help="GT counted in the statistics: 'all' (default) or a difficulty "
                   "level of the evaluator (e.g. moderate: GT valid at that level)")
    p.add_argument('--oracle-level', default='moderate',
                   help='difficulty level of the oracle AP (default moderate)')
    p.add_argument('--tta', action='store_true',
                   help='flip test-time augmentation (monogae.models.tta: the image and '
                   'its mirror image, predictions merged)')
    p.add_argument('--device', default=None,
                   help="'cpu' or 'cuda' (default: cuda when available)")
    p.add_argument('--cfg-options', nargs='+', action=DictAction,
                   help='override settings of the config, key=value (xxx=yyy format)')
    return p


def _fail(msg):
    raise SystemExit(f'error: {msg}')


def load_config(args):
    if not osp.isfile(args.config):
        _fail(f'config not found: {args.config}')
    from monogae.engine import check_checkpoint, load_run_config
    cfg = load_run_config(args.config, 'none', args.cfg_options)
    why = check_checkpoint(args.checkpoint)
    if why is not None:
        _fail(f'checkpoint {args.checkpoint}: {why}')
    return cfg


def evaluator_config(cfg) -> dict:
    """The test evaluator's metric config (the first of a list that the analysis
    understands), with its ann_file checked."""
    ev = cfg.get('test_evaluator', None)
    cands = ev if isinstance(ev, (list, tuple)) else [ev]
    metric = next((m for m in cands if m and m.get('type') in _METRICS), None)
    if metric is None:
        _fail(f'the config has no test_evaluator of type {" or ".join(_METRICS)}')
    ann = metric.get('ann_file', None)
    if not ann:
        _fail('test_evaluator has no ann_file')
    if not osp.isfile(ann):
        _fail(f'ann_file of test_evaluator not found: {ann}')
    return copy.deepcopy(metric)


def build_model(cfg, checkpoint, device):
    import torch
    from mmdet3d.registry import MODELS
    from mmengine.runner import load_checkpoint

    from monogae.apis.inferencer import MonoGAEInferencer
    model_cfg = copy.deepcopy(cfg.model)
    MonoGAEInferencer._strip_init(model_cfg)  # weights come from the checkpoint
    model = MODELS.build(model_cfg)
    try:
        ckpt = load_checkpoint(model, checkpoint, map_location='cpu', strict=False,
                               logger='silent')
    except Exception as e:  # corrupt or foreign files
        _fail(f'checkpoint {checkpoint} cannot be loaded: {type(e).__name__}: {e}')
    state = ckpt.get('state_dict', ckpt) if isinstance(ckpt, dict) else {}
    own = model.state_dict()
    fit = sum(1 for k, v in state.items() if k in own and own[k].shape == v.shape)
    if fit < 0.9 * len(own):
        _fail(f'checkpoint {checkpoint} does not fit the model of the config: {fit} of '
              f'{len(own)} tensors match')
    if device is None:
        device = 'cuda' if torch.cuda.is_available() else 'cpu'
    return model.to(device).eval()


def build_dataloader(cfg, max_frames=None):
    from mmengine.runner import Runner
    dl = copy.deepcopy(cfg.test_dataloader)
    if max_frames is not None:
        if max_frames < 1:
            _fail(f'--max-frames must be >= 1, got {max_frames}')
        dl.dataset.indices = int(max_frames)
    return Runner.build_dataloader(dl)


def run_inference(model, dataloader, max_frames=None):
    """:func:`prediction_record` of every test frame (at most ``max_frames``)."""
    import torch

    from monogae.evaluation.error_analysis import prediction_record
    records = []
    n_total = len(dataloader.dataset)
    if max_frames:
        n_total = min(n_total, max_frames)
    t0, last = time.time(), 0.0
    with torch.no_grad():
        for batch in dataloader:
            for ds in model.test_step(batch):
                records.append(prediction_record(ds))
            now = time.time() - t0
            if now - last > 10 or len(records) >= n_total:
                print(f'[analyze_errors] inference {len(records)}/{n_total} frames '
                      f'({now:.0f} s)', flush=True)
                last = now
            if max_frames and len(records) >= max_frames:
                break
    return records[:max_frames] if max_frames else records


def run(args):
    cfg = load_config(args)
    metric_cfg = evaluator_config(cfg)
    import monogae  # noqa: F401  (registers the plugin)
    from mmdet3d.registry import METRICS
    from mmdet3d.utils import register_all_modules

    from monogae.evaluation.cli import print_and_save
    from monogae.evaluation.error_analysis import (analyze, format_error_tables,
                                                   format_oracle_table, prepare_annos,
                                                   protocol_from_metric)
    register_all_modules(init_default_scope=True)
    metric = METRICS.build(metric_cfg)
    protocol = protocol_from_metric(metric, args.oracle_level, match_iou=args.match_iou)
    if args.level != 'all':
        lv = next((lv for lv in metric.levels if lv.name == args.level), None)
        if lv is None:
            _fail(f'--level {args.level!r}: the evaluator has the levels '
                  f'{[lv.name for lv in metric.levels]} (or use all)')
        protocol.stats_level = lv
    model = build_model(cfg, args.checkpoint, args.device)
    if args.tta:
        from monogae.models.tta import MonoGAETTAModel, flip_tta_pipeline
        cfg.test_dataloader.dataset.pipeline = flip_tta_pipeline(
            cfg.test_dataloader.dataset.pipeline)
        model = MonoGAETTAModel(module=model).eval()
    dataloader = build_dataloader(cfg, args.max_frames)
    records = run_inference(model, dataloader, args.max_frames)
    if not records:
        _fail('the test dataloader gave no frames')
    ds_classes = list((getattr(dataloader.dataset, 'metainfo', None) or {}).get(
        'classes', []) or []) or None
    inp = prepare_annos(records, metric.ann_file, protocol, ds_classes)
    res = analyze(inp.gts, inp.dts, inp.cam2imgs, inp.classes, protocol, inp.names,
                  planes=inp.planes)
    res.update(config=args.config, checkpoint=args.checkpoint, ann_file=metric.ann_file)
    return print_and_save([format_error_tables(res), format_oracle_table(res)], res,
                          args.json)


def main(argv=None):
    from monogae.evaluation.cli import run_main
    run_main(build_parser, run, argv)


if __name__ == '__main__':
    main()

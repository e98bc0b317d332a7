"""How good can the ground-plane depth be on a dataset?  (oracle analysis of plane sources)

    python tools/ground_oracle.py DATA_ROOT [--prefix dair_v2x_i_infos] [--split val]
        [--classes Car] [--difficulty moderate] [--noise 0 1 2] [--json OUT]
        [--config CONFIG --checkpoint CKPT [--cfg-options k=v ...]]

Reads ``DATA_ROOT/<prefix>_<split>.pkl`` (and ``<prefix>_train.pkl`` for the per-camera
mean / medians of the refined maps) and prints, per plane source and centre noise, the
depth error and the fraction of true boxes still at 3D IoU >= 0.5 when their depth comes
from the plane (see ``monogae.evaluation.ground_oracle``).  With ``--config`` and
``--checkpoint`` the model's predicted plane maps of the split are a source too (how
much of the ground the model has learned, at the true centres).
"""
import argparse
import json
import os.path as osp
import sys

import mmengine
from mmengine.config import DictAction

sys.path.insert(0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects', 'MonoGAE'))
from monogae.evaluation.ground_oracle import (format_ground_oracle,  # noqa: E402
                                              ground_depth_oracle, predicted_ground_maps)


def model_maps(args):
    """The model's plane maps of ``DATA_ROOT/<prefix>_<split>.pkl`` (test pipeline)."""
    import copy

    from mmdet3d.registry import DATASETS, MODELS
    from mmengine.registry import init_default_scope
    from mmengine.runner import load_checkpoint

    from monogae.engine import check_checkpoint, load_run_config
    why = check_checkpoint(args.checkpoint)
    if why is not None:
        raise SystemExit(f'checkpoint {args.checkpoint}: {why}')
    cfg = load_run_config(args.config, 'none', args.cfg_options)
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    import monogae  # noqa: F401  (registers the plugin)
    model = MODELS.build(cfg.model)
    load_checkpoint(model, args.checkpoint, map_location='cpu', logger='silent')
    model.eval()
    ds_cfg = copy.deepcopy(cfg.test_dataloader.dataset)
    ds_cfg.data_root = args.data_root
    ds_cfg.ann_file = f'{args.prefix}_{args.split}.pkl'
    return predicted_ground_maps(model, DATASETS.build(ds_cfg))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('data_root')
    p.add_argument('--prefix', default='dair_v2x_i_infos')
    p.add_argument('--split', default='val')
    p.add_argument('--classes', nargs='+', default=['Car'])
    p.add_argument('--difficulty', default='moderate')
    p.add_argument('--noise', nargs='+', type=float, default=[0.0, 1.0, 2.0])
    p.add_argument('--stride', type=int, default=16)
    p.add_argument('--iou', type=float, default=0.5)
    p.add_argument('--json', default=None)
    p.add_argument('--config', default=None, help='with --checkpoint: add the model\'s '
                   'predicted plane maps as a source')
    p.add_argument('--checkpoint', default=None)
    p.add_argument('--cfg-options', nargs='+', action=DictAction)
    args = p.parse_args(argv)
    if (args.config is None) != (args.checkpoint is None):
        raise SystemExit('--config and --checkpoint go together')

    def load(split):
        path = osp.join(args.data_root, f'{args.prefix}_{split}.pkl')
        if not osp.isfile(path):
            return None, path
        data = mmengine.load(path)
        if not isinstance(data, dict) or 'data_list' not in data:
            raise SystemExit(f'{path}: not an info file (no data_list)')
        return data, path

    val, path = load(args.split)
    if val is None:
        raise SystemExit(f'{path}: no such info file')
    train, _ = load('train') if args.split != 'train' else (None, None)
    names = val.get('metainfo', {}).get('classes', ['Car', 'Pedestrian', 'Cyclist'])
    res = ground_depth_oracle(val['data_list'], train['data_list'] if train else None,
                              classes=args.classes, class_names=names,
                              difficulty=args.difficulty, noise_px=args.noise,
                              stride=args.stride, iou_thr=args.iou,
                              model_maps=model_maps(args) if args.config else None)
    print(format_ground_oracle(res))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == '__main__':
    sys.exit(0 if main() is not None else 1)

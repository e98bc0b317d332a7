"""How good can the ground-plane depth be on a dataset?  (oracle analysis of plane sources)

    python tools/ground_oracle.py DATA_ROOT [--prefix dair_v2x_i_infos] [--split val]
        [--classes Car] [--difficulty moderate] [--noise 0 1 2] [--json OUT]

Reads ``DATA_ROOT/<prefix>_<split>.pkl`` (and ``<prefix>_train.pkl`` for the per-camera
mean of the refined maps) and prints, per plane source and centre noise, the depth error
and the fraction of true boxes still at 3D IoU >= 0.5 when their depth comes from the
plane (see ``monogae.evaluation.ground_oracle``).
"""
import argparse
import json
import os.path as osp
import sys

import mmengine

from monogae.evaluation.ground_oracle import format_ground_oracle, ground_depth_oracle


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
    args = p.parse_args(argv)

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
                              stride=args.stride, iou_thr=args.iou)
    print(format_ground_oracle(res))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == '__main__':
    sys.exit(0 if main() is not None else 1)

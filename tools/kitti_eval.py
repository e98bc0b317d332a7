#!/usr/bin/env python
"""KITTI-protocol evaluation of KITTI-format text folders (CPU).

    python tools/kitti_eval.py GT_DIR PRED_DIR \
        --classes Car Pedestrian Cyclist --iou 0.5 0.25 0.25 \
        [--metric R40|R11] [--difficulty-mode kitti|dair|overall] \
        [--merge Car=Car,Van,Truck,Bus ...] [--max-distance M] \
        [--roi-mask FILE_OR_DIR [--calib-dir DIR] [--roi-min-row 200]] \
        [--json OUT]

GT_DIR and PRED_DIR hold one ``{id}.txt`` per frame in the KITTI label
format (predictions with the 16th score field).  Every GT frame is
evaluated; frames missing from PRED_DIR count as no detections, prediction
files without GT are reported and ignored.  Prints the protocol and the
table; ``--json`` writes ``{"<class>": {"3d": {"easy": AP, "moderate": AP,
"hard": AP}, "bev": {...}, "2d": {...}}}`` with AP in percent.
"""
import os.path as osp
import sys

sys.path.insert(
    0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects',
                'MonoGAE'))

# the package (and mmdet3d) is imported here, before the arguments are parsed
from monogae.evaluation.cli import (eval_arg_parser, parse_merge,  # noqa: E402
                                    print_and_save, read_label_folders,
                                    roi_from_args, run_main)
from monogae.evaluation.evaluate import (apply_protocol,  # noqa: E402
                                         difficulty_levels, evaluate_kitti,
                                         format_kitti_table, kitti_json)
from monogae.evaluation.info_io import check_dair_states  # noqa: E402
from monogae.evaluation.protocol import describe_protocol  # noqa: E402

__all__ = ['parse_merge', 'build_parser', 'run', 'main']


def build_parser():
    p = eval_arg_parser(
        'KITTI-protocol AP of KITTI-format label folders (CPU).',
        classes=['Car', 'Pedestrian', 'Cyclist'],
        iou_default=None,
        iou_help='one 3D/BEV/2D IoU threshold per class (default '
        '0.5 0.25 0.25)')
    p.add_argument('--difficulty-mode',
                   choices=['kitti', 'dair', 'overall'],
                   default='kitti')
    p.add_argument('--merge',
                   nargs='*',
                   default=None,
                   help='class merging, e.g. Car=Car,Van,Truck,Bus')
    return p


def run(args):
    iou = args.iou if args.iou is not None else \
        [dict(car=0.5, pedestrian=0.25, cyclist=0.25).get(c.lower(), 0.5)
         for c in args.classes]
    if len(iou) != len(args.classes):
        raise SystemExit(f'--iou needs one value per class: {len(iou)} '
                         f'values for {len(args.classes)} classes')
    ids, gts, dts, names = read_label_folders(args.gt_dir, args.pred_dir)
    if args.difficulty_mode == 'dair':
        for g, n in zip(gts, names):
            check_dair_states(g, n)
    roi, fxs = roi_from_args(args, ids)
    merge = parse_merge(args.merge)
    gts, dts, _ = apply_protocol(gts, dts, merge or None, False, roi, fxs,
                                 args.max_distance, names)
    settings = {c: t for c, t in zip(args.classes, iou)}
    _, raw = evaluate_kitti(gts,
                            dts,
                            args.classes,
                            settings,
                            metric=args.metric,
                            difficulties=difficulty_levels(
                                args.difficulty_mode),
                            device=args.device)
    header = 'kitti_eval | ' + describe_protocol(
        metric=f'AP|{args.metric}',
        difficulty=args.difficulty_mode,
        classes=args.classes,
        iou=', '.join(f'{c} {t:.2f}' for c, t in settings.items()),
        class_merge=merge or None,
        max_distance=args.max_distance,
        roi_mask=args.roi_mask,
        frames=len(ids),
        gt_dir=args.gt_dir,
        pred_dir=args.pred_dir)
    return print_and_save([format_kitti_table(raw, header)], kitti_json(raw),
                          args.json)


def main(argv=None):
    run_main(build_parser, run, argv)


if __name__ == '__main__':
    main()

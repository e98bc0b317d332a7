#!/usr/bin/env python
"""Rope3D evaluation of KITTI-format text folders (CPU).

    python tools/rope3d_eval.py GT_DIR PRED_DIR --denorm-dir DIR \
        [--iou 0.5 [0.7]] [--classes Car Big_Vehicle Cyclist Pedestrian] \
        [--roi-mask MASK_DIR --calib-dir CALIB_DIR] [--max-distance M] \
        [--weights 8 2] [--no-merge] [--no-pedestrian-ry] [--json OUT]

Reproduces the Rope3D devkit's protocol (see ``monogae.evaluation.rope3d``):
fine GT types merged to the four coarse classes (other types dropped), the
optional ROI mask on GT and predictions, pedestrian detections given their
matched GT heading, then AP3D (KITTI protocol, one level without
difficulty limits) and the similarity terms ACS, AOS, AAS, AGD, their mean
S and Rope_score = (w1 AP + w2 S) / (w1 + w2).  Every GT frame is
evaluated; missing prediction files count as no detections.  ``--json``
writes ``{"<class>": {"AP", "ACS", "AOS", "AAS", "AGD", "S",
"rope_score"}}`` in percent (for the first ``--iou``).
"""
import os.path as osp
import sys

sys.path.insert(
    0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects',
                'MonoGAE'))

# the package (and mmdet3d) is imported here, before the arguments are parsed
from monogae.evaluation.cli import (eval_arg_parser,  # noqa: E402
                                    print_and_save, read_label_folders,
                                    roi_from_args, run_main)
from monogae.evaluation.evaluate import (apply_protocol,  # noqa: E402
                                         evaluate_rope3d, format_kitti_table,
                                         format_rope3d_table, rope3d_json)
from monogae.evaluation.kitti_format import read_denorm  # noqa: E402
from monogae.evaluation.protocol import (ROPE3D_FINE_TO_COARSE,  # noqa: E402
                                         describe_protocol)

__all__ = ['build_parser', 'run', 'main']


def build_parser():
    p = eval_arg_parser(
        'Rope3D AP3D, similarity terms and Rope_score (CPU).',
        classes=['Car', 'Big_Vehicle', 'Cyclist', 'Pedestrian'],
        iou_default=[0.5],
        iou_help='3D IoU threshold(s) of the AP')
    p.add_argument('--denorm-dir',
                   required=True,
                   help='denorm/{id}.txt ground planes a b c d')
    p.add_argument('--weights',
                   nargs=2,
                   type=float,
                   default=[8.0, 2.0],
                   metavar=('W_AP', 'W_S'))
    p.add_argument('--match-iou', type=float, default=0.5)
    p.add_argument('--min-height-3d', type=float, default=1.0)
    p.add_argument('--no-merge',
                   action='store_true',
                   help='GT already uses the coarse classes')
    p.add_argument('--no-pedestrian-ry',
                   action='store_true',
                   help='keep predicted pedestrian headings')
    return p


def run(args):
    ids, gts, dts, names = read_label_folders(args.gt_dir, args.pred_dir)
    denorms = [read_denorm(osp.join(args.denorm_dir, f'{i}.txt')) for i in ids]
    roi, fxs = roi_from_args(args, ids)
    merge = None if args.no_merge else ROPE3D_FINE_TO_COARSE
    gts, dts, _ = apply_protocol(gts, dts, merge, merge is not None, roi, fxs,
                                 args.max_distance, names)
    _, raw = evaluate_rope3d(gts,
                             dts,
                             denorms,
                             args.classes,
                             args.iou,
                             metric=args.metric,
                             match_iou=args.match_iou,
                             min_height_3d=args.min_height_3d,
                             weights=args.weights,
                             pedestrian_ry_gt=not args.no_pedestrian_ry,
                             device=args.device)
    header = 'rope3d_eval | ' + describe_protocol(
        metric=f'AP3D|{args.metric}',
        classes=args.classes,
        iou=args.iou,
        class_merge=merge,
        match_iou=args.match_iou,
        min_height_3d=args.min_height_3d,
        pedestrian_ry_from_gt=not args.no_pedestrian_ry,
        roi_mask=args.roi_mask,
        max_distance=args.max_distance,
        frames=len(ids))
    return print_and_save(
        [format_kitti_table(raw, header), format_rope3d_table(raw)],
        rope3d_json(raw, args.iou[0]), args.json)


def main(argv=None):
    run_main(build_parser, run, argv)


if __name__ == '__main__':
    main()

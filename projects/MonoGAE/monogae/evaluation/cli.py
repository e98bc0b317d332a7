"""What ``tools/kitti_eval.py`` and ``tools/rope3d_eval.py`` share: the common
command-line arguments, reading the GT / prediction folders, the ROI mask with
its per-frame focal lengths, printing the tables and the ``--json`` file, and
``main``'s error handling."""
import argparse
import json
import logging
import os
import os.path as osp
import sys
from typing import Callable, List, Optional, Sequence, Tuple

from .kitti_format import list_label_ids, read_calib_p2, read_kitti_dir
from .protocol import RoiMask

__all__ = [
    'parse_merge', 'eval_arg_parser', 'read_label_folders', 'roi_from_args',
    'print_and_save', 'run_main'
]


def parse_merge(items):
    """``['Car=Car,Van', ...]`` -> ``{'Car': ['Car', 'Van']}``."""
    out = {}
    for item in items or []:
        if '=' not in item:
            raise ValueError(f'--merge {item!r}: expected TARGET=SRC1,SRC2')
        target, sources = item.split('=', 1)
        srcs = [s.strip() for s in sources.split(',') if s.strip()]
        if not target.strip() or not srcs:
            raise ValueError(f'--merge {item!r}: empty target or sources')
        out[target.strip()] = srcs
    return out


def eval_arg_parser(description: str, classes: Sequence[str],
                    iou_default: Optional[List[float]],
                    iou_help: str) -> argparse.ArgumentParser:
    """Parser with the arguments of both tools: ``gt_dir``, ``pred_dir``,
    ``--classes``, ``--iou``, ``--metric``, ``--max-distance``, the ROI mask
    (``--roi-mask``, ``--roi-min-row``, ``--calib-dir``), ``--device`` and
    ``--json``; each tool adds its own."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument('gt_dir')
    p.add_argument('pred_dir')
    p.add_argument('--classes', nargs='+', default=list(classes))
    p.add_argument('--iou',
                   nargs='+',
                   type=float,
                   default=iou_default,
                   help=iou_help)
    p.add_argument('--metric', choices=['R40', 'R11'], default='R40')
    p.add_argument('--max-distance', type=float, default=None)
    p.add_argument('--roi-mask',
                   default=None,
                   help='mask image, or folder of {fx}_*mask.jpg per camera')
    p.add_argument('--roi-min-row', type=int, default=200)
    p.add_argument('--calib-dir',
                   default=None,
                   help='calib/{id}.txt with P2 (for a per-camera mask '
                   'folder)')
    p.add_argument('--device', choices=['auto', 'cpu', 'cuda'], default='auto')
    p.add_argument('--json', default=None, help='write the results here')
    return p


def read_label_folders(
        gt_dir: str,
        pred_dir: str) -> Tuple[List[str], List[dict], List[dict], List[str]]:
    """Frame ids (every GT file), GT annos, prediction annos (no detections
    where the prediction file is missing) and the GT file names.  Prediction
    files without GT are reported and ignored."""
    ids = list_label_ids(gt_dir)
    if not ids:
        raise SystemExit(f'no *.txt label files in {gt_dir}')
    extra = sorted(set(list_label_ids(pred_dir)) - set(ids))
    if extra:
        logging.warning(
            '%d prediction files have no GT file and are '
            'ignored (e.g. %s)', len(extra), extra[0])
    gt = read_kitti_dir(gt_dir, ids, with_score=False)
    dt = read_kitti_dir(pred_dir, ids, with_score=True, missing_ok=True)
    names = [osp.join(gt_dir, f'{i}.txt') for i in ids]
    return ids, [gt[i] for i in ids], [dt[i] for i in ids], names


def roi_from_args(args, ids: Sequence[str]):
    """``(RoiMask or None, per-frame fx or None)`` from ``--roi-mask``,
    ``--roi-min-row`` and ``--calib-dir`` (a per-camera mask folder needs the
    focal lengths of ``calib/{id}.txt``)."""
    roi, fxs = None, None
    if args.roi_mask:
        roi = RoiMask(args.roi_mask, args.roi_min_row)
        if osp.isdir(args.roi_mask):
            if not args.calib_dir:
                raise SystemExit('a per-camera --roi-mask folder needs '
                                 '--calib-dir')
            fxs = [
                read_calib_p2(osp.join(args.calib_dir, f'{i}.txt'))[0, 0]
                for i in ids
            ]
    return roi, fxs


def print_and_save(tables: Sequence[str], result: dict,
                   json_path: Optional[str]) -> dict:
    """Print the tables; write ``result`` to ``json_path`` when given."""
    for table in tables:
        print(table)
    if json_path:
        d = osp.dirname(json_path)
        if d:
            os.makedirs(d, exist_ok=True)
        with open(json_path, 'w') as f:
            json.dump(result, f, indent=2)
        print(f'wrote {json_path}')
    return result


def run_main(build_parser: Callable[[], argparse.ArgumentParser],
             run: Callable, argv=None) -> None:
    """Parse ``argv`` and call ``run(args)``; a missing file or a bad value
    ends the program with ``error: ...`` on stderr and exit code 2."""
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(message)s')
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except (FileNotFoundError, ValueError) as e:
        print(f'error: {e}', file=sys.stderr)
        sys.exit(2)

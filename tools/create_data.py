"""Convert DAIR-V2X-I or Rope3D raw data to mmdet3d 1.x info files.

    python tools/create_data.py dair-v2x-i --root RAW [--out OUT] [--workers N] \
        [--split-file single-infrastructure-split-data.json] [--ground {extrinsic,fit}]
    python tools/create_data.py rope3d --root RAW [--out OUT] [--workers N]
    python tools/create_data.py camera-ground-points --info TRAIN_INFOS.pkl [--out FILE]

Writes ``{OUT}/{dataset}_infos_{split}.pkl`` (dataset = dair_v2x_i / rope3d) and
``{OUT}/{dataset}_convert_summary.json``, and from the training split
``{OUT}/{dataset}_camera_ground_points.pkl`` (each fixed camera's ground points, the
prior of ``MonoGAE(ground_prior='camera_map')``; the ``camera-ground-points`` command
writes it from an existing training info file); prints a progress bar and a summary table
(frames, objects per class, skipped frames/objects by reason with files, frames without
labels, 2D-vs-projected-3D box IoU per class, ground-plane residuals, extrinsic
orthonormality).  ``img_path`` in the info files is relative to OUT (default RAW).
"""
import argparse
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('dataset', choices=['dair-v2x-i', 'rope3d', 'camera-ground-points'])
    p.add_argument('--root', default=None, help='raw dataset root')
    p.add_argument('--info', default=None,
                   help='camera-ground-points: the training info file')
    p.add_argument('--out', default=None,
                   help='output folder (default: --root); camera-ground-points: the file '
                        '(default: {dataset}_camera_ground_points.pkl beside --info)')
    p.add_argument('--workers', type=int, default=4, help='parallel processes')
    p.add_argument('--split-file', default=None,
                   help='dair-v2x-i: official split JSON {"train": [...], "val": [...], '
                        '"test": [...]} (without it: one "all" split)')
    p.add_argument('--ground', default='extrinsic', choices=['extrinsic', 'fit'],
                   help='dair-v2x-i ground plane: virtual-LiDAR z=0 plane (default) or a '
                        'robust fit to the bottom centres of frames sharing the extrinsics')
    p.add_argument('--splits', nargs='+', default=None, help='convert only these splits')
    args = p.parse_args(argv)
    if args.dataset == 'camera-ground-points' and not args.info:
        p.error('camera-ground-points needs --info TRAIN_INFOS.pkl')
    if args.dataset != 'camera-ground-points' and not args.root:
        p.error(f'{args.dataset} needs --root RAW')
    return args


def camera_ground_points_from_info(info: str, out=None) -> int:
    import os.path as osp

    from mmengine.fileio import load

    from monogae.datasets.converters.common import write_camera_ground_points
    if not osp.isfile(info):
        print(f'error: info file {info} not found', file=sys.stderr)
        return 2
    try:
        data = load(info)
        data_list = data['data_list']
    except Exception as err:  # noqa: BLE001 - corrupt or not an info file
        print(f'error: {info}: not an mmdet3d 1.x info file ({err})', file=sys.stderr)
        return 2
    if out is None:
        stem = osp.basename(info).split('_infos_')[0]
        out = osp.join(osp.dirname(info), f'{stem}_camera_ground_points.pkl')
    try:
        write_camera_ground_points(data_list, out, source=info)
    except (KeyError, ValueError) as err:
        print(f'error: {info}: {err}', file=sys.stderr)
        return 2
    return 0


def main(argv=None):
    args = parse_args(argv)
    if args.dataset == 'camera-ground-points':
        return camera_ground_points_from_info(args.info, args.out)
    from monogae.datasets.converters import (ConversionError, convert_dair_v2x_i,
                                             convert_rope3d)
    try:
        if args.dataset == 'dair-v2x-i':
            convert_dair_v2x_i(args.root, args.out, split_file=args.split_file,
                               workers=args.workers, ground=args.ground, splits=args.splits)
        else:
            if args.split_file or args.ground != 'extrinsic':
                print('error: --split-file/--ground are dair-v2x-i options', file=sys.stderr)
                return 2
            convert_rope3d(args.root, args.out, workers=args.workers, splits=args.splits)
    except ConversionError as err:
        print(f'error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())

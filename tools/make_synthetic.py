"""Write a synthetic roadside dataset in the raw DAIR-V2X-I or Rope3D layout.

    python tools/make_synthetic.py --format dair-v2x-i --out data/synthetic_dair \
        --frames 400 --val-frames 100 --seed 0 [--scale 0.25] [--test-frames 0]

Then convert it like real data, e.g.
    python tools/create_data.py dair-v2x-i --root data/synthetic_dair \
        --split-file data/synthetic_dair/single-infrastructure-split-data.json
    python tools/create_data.py rope3d --root data/synthetic_rope3d

Scenes: a few intersections (camera height 5-8 m, pitch 8-20 deg, small roll, 1920x1080
intrinsics scaled by --scale), non-flat textured roads with lane markings, 3-30 shaded
box objects per frame (car, van, truck, bus, pedestrian, cyclist, motorcyclist,
tricyclist, traffic cones) at 10-120 m with occlusion, truncation and 2D boxes from the
rendering.  Deterministic per seed.  ``synthetic_gt.json`` in --out records the truth.
"""
import argparse
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--format', required=True, choices=['dair-v2x-i', 'rope3d'])
    p.add_argument('--out', required=True, help='output root of the raw dataset')
    p.add_argument('--frames', type=int, required=True, help='training frames')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--scale', type=float, default=0.25,
                   help='written resolution relative to 1920x1080 (default 0.25: 480x270)')
    p.add_argument('--val-frames', type=int, default=None,
                   help='validation frames (default frames // 4)')
    p.add_argument('--test-frames', type=int, default=0,
                   help='dair-v2x-i only: unlabelled test frames')
    p.add_argument('--extra-train-frames', type=int, default=0,
                   help='further training frames, drawn after the val and test frames (the '
                        'held-out frames stay those without them)')
    p.add_argument('--sites', type=int, default=4, help='number of intersections')
    p.add_argument('--workers', type=int, default=1, help='parallel processes')
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from monogae.datasets.synthetic import make_synthetic
    try:
        make_synthetic(args.format, args.out, args.frames, seed=args.seed, scale=args.scale,
                       val_frames=args.val_frames, test_frames=args.test_frames,
                       sites=args.sites, workers=args.workers,
                       extra_train_frames=args.extra_train_frames)
    except ValueError as err:
        print(f'error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())

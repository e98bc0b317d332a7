"""Export a trained MonoGAE model's inference graph to TorchScript, for one camera.

    python tools/export.py CONFIG CHECKPOINT --calib CALIB --out model.pt
                           [--denorm DENORM] [--camera-ground-points FILE]
                           [--image FRAME.jpg | --ori-shape 1080 1920] [--device cpu]

The graph maps the normalised network input (B, 3, H, W) to the raw last-layer outputs
and the ground-plane map (``monogae.apis.export.OUTPUT_NAMES``); it is traced for the
input size and the intrinsics of this camera (CALIB: Rope3D ``P2:`` text or DAIR-V2X-I
``camera_intrinsic`` JSON), checked against the eager model, and loads with
``torch.jit.load`` alone.  The camera's ground plane (DENORM: Rope3D ``denorm`` text, or a JSON
with ``denorm``, as for ``tools/infer.py``) and, for
models with the camera ground prior, its ground points are fixed in the graph too.
Post-processing stays in Python
(``monogae.apis.export.decode_outputs``).  See ``monogae/apis/export.py`` for what
exports and what does not.
"""
import argparse
import os
import os.path as osp
import sys
import time

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
sys.path.insert(0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects', 'MonoGAE'))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('config')
    p.add_argument('checkpoint')
    p.add_argument('--calib', required=True, help='camera calibration file')
    p.add_argument('--out', required=True, help='TorchScript file to write')
    p.add_argument('--denorm', default=None,
                   help="the camera's ground plane (needed by configs with a ground prior "
                   'such as the small config)')
    p.add_argument('--camera-ground-points', default=None,
                   help="the training data's {dataset}_camera_ground_points.pkl (models with "
                   "ground_prior='camera_map'; without it the prior is the calibrated plane)")
    p.add_argument('--image', default=None, help='a frame of the camera (for its size)')
    p.add_argument('--ori-shape', type=int, nargs=2, default=(1080, 1920),
                   metavar=('H', 'W'), help='original frame size when --image is not given')
    p.add_argument('--device', default='cpu')
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    import torch

    from monogae.apis import MonoGAEInferencer
    from monogae.apis.calib import CalibrationError
    from monogae.apis.inferencer import InferenceError
    image = None
    if args.image:
        import cv2
        image = cv2.imread(args.image)
        if image is None:
            raise SystemExit(f'[export] cannot read image {args.image}')
    try:
        inf = MonoGAEInferencer(args.config, args.checkpoint, cam2img=args.calib,
                                denorm=args.denorm, device=args.device,
                                camera_ground_points=args.camera_ground_points)
        os.makedirs(osp.dirname(osp.abspath(args.out)), exist_ok=True)
        traced, diff, data = inf.export_torchscript(args.out, image=image,
                                                    ori_shape=args.ori_shape)
    except (CalibrationError, InferenceError, RuntimeError) as e:
        raise SystemExit(f'[export] {e}')
    imgs = inf.model.data_preprocessor(data, False)['inputs']['imgs']
    with torch.inference_mode():
        traced(imgs)
        t0 = time.perf_counter()
        traced(imgs)
        dt = time.perf_counter() - t0
    print(f'[export] wrote {args.out}: input {tuple(imgs.shape)}, max abs difference from '
          f'the eager model {diff:.2e}, one forward {dt * 1e3:.0f} ms')


if __name__ == '__main__':
    main()

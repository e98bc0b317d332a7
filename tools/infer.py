"""Run a trained MonoGAE model on an image, a folder of images or a video.

    python tools/infer.py INPUT --calib CALIB [--denorm DENORM] --config CFG
                          --checkpoint CKPT --out DIR [--score-thr 0.2] [--device cpu]
                          [--frame camera|ground] [--plain-boxes]

INPUT comes from one fixed roadside camera; CALIB is its calibration (Rope3D ``P2:`` text
or DAIR-V2X-I ``camera_intrinsic`` JSON) and DENORM its ground plane (Rope3D ``denorm``
text, or a JSON with ``denorm``), both for the original image size.  Writes
``DIR/kitti/{name}.txt`` (KITTI lines with scores, always in the camera frame),
``DIR/results.json``, pictures in ``DIR/vis/`` and, for a video,
``DIR/{video name}_pred.mp4``.

With DENORM the pictures show the boxes standing on the ground plane (upright along its
normal, heading projected onto it) and the bird's-eye view in the ground frame;
``--plain-boxes`` draws the yaw-only camera boxes.  ``--frame ground`` (needs DENORM)
writes the boxes of ``results.json`` in the ground frame of docs/conventions.md
(``[x, y, z, l, w, h, yaw]``: bottom centre, size, yaw on the ground) with the frame's
``camera_to_ground`` transform; the KITTI files stay in the camera frame (noted in
``DIR/kitti/README.md`` and printed).
"""
import argparse
import json
import os
import os.path as osp
import sys

# Idle OpenMP threads must not spin: with active waiting they starve the deformable-
# attention kernel's own threads (measured: 2.7x slower training steps on 2 cores).
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

import numpy as np

sys.path.insert(0, osp.join(osp.dirname(osp.abspath(__file__)), '..', 'projects', 'MonoGAE'))

IMAGE_EXT = ('.jpg', '.jpeg', '.png', '.bmp')
KITTI_README = """KITTI label files of tools/infer.py --frame ground

The *.txt files here are in the CAMERA frame (x right, y down, z forward, metres), KITTI
fields `type trunc occ alpha x1 y1 x2 y2 h w l x y z ry score` with (x, y, z) the
bottom centre: they are what the project's KITTI readers and evaluators expect.
The ground-frame boxes are in ../results.json (`boxes_3d`, `box_format`,
`camera_to_ground`); see docs/conventions.md, "Ground frame".
"""
VIDEO_EXT = ('.mp4', '.avi', '.mov', '.mkv')


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('input', help='image, folder of images or video')
    p.add_argument('--calib', required=True, help='camera calibration file')
    p.add_argument('--denorm', default=None, help='ground plane file')
    p.add_argument('--camera-ground-points', default=None,
                   help="the training data's camera ground points file (models with "
                        "ground_prior='camera_map'; needs --denorm)")
    p.add_argument('--config', required=True)
    p.add_argument('--checkpoint', required=True)
    p.add_argument('--out', required=True, help='output folder')
    p.add_argument('--score-thr', type=float, default=0.2)
    p.add_argument('--device', default='cpu')
    p.add_argument('--frame', default='camera', choices=['camera', 'ground'],
                   help='frame of the boxes in results.json (ground needs --denorm); the '
                   'KITTI files are always in the camera frame')
    p.add_argument('--plain-boxes', action='store_true',
                   help='draw the yaw-only camera boxes, not boxes standing on the plane')
    p.add_argument('--max-frames', type=int, default=None, help='video: stop after N frames')
    p.add_argument('--amp', action='store_true',
                   help='bf16 autocast of backbone and neck on CPU (fp16 autocast on '
                   'CUDA): faster, bf16 rounding')
    p.add_argument('--no-optimize', action='store_true',
                   help='keep the model as built (no conv-BN fusion / channels-last)')
    return p.parse_args(argv)


def iter_frames(path, max_frames=None):
    """Yield (name, BGR image) from an image, a folder or a video; errors name the file."""
    import cv2
    if not osp.exists(path):
        raise SystemExit(f'[infer] input not found: {path}')
    if osp.isdir(path):
        files = sorted(f for f in os.listdir(path) if f.lower().endswith(IMAGE_EXT))
        if not files:
            raise SystemExit(f'[infer] no images ({", ".join(IMAGE_EXT)}) in {path}')
        for f in files:
            img = cv2.imread(osp.join(path, f))
            if img is None:
                raise SystemExit(f'[infer] cannot read image {osp.join(path, f)}')
            yield osp.splitext(f)[0], img
    elif path.lower().endswith(VIDEO_EXT):
        cap = cv2.VideoCapture(path)
        if not cap.isOpened():
            raise SystemExit(f'[infer] cannot open video {path}')
        i = 0
        while max_frames is None or i < max_frames:
            ok, img = cap.read()
            if not ok:
                break
            yield f'{i:06d}', img
            i += 1
        cap.release()
        if i == 0:
            raise SystemExit(f'[infer] video {path} has no readable frame')
    else:
        img = cv2.imread(path)
        if img is None:
            raise SystemExit(f'[infer] cannot read image {path}')
        yield osp.splitext(osp.basename(path))[0], img


def main(argv=None):
    args = parse_args(argv)
    import cv2

    from monogae.apis import CalibrationError, InferenceError, MonoGAEInferencer
    from monogae.apis.inferencer import CAMERA_BOX_FORMAT, GROUND_BOX_FORMAT
    from monogae.visualization import render_sample
    if args.frame == 'ground' and args.denorm is None:
        raise SystemExit('[infer] --frame ground needs the ground plane: --denorm DENORM')
    try:
        inf = MonoGAEInferencer(args.config, args.checkpoint, cam2img=args.calib,
                                denorm=args.denorm, device=args.device,
                                score_thr=args.score_thr, optimize=not args.no_optimize,
                                amp=args.amp, frame=args.frame,
                                camera_ground_points=args.camera_ground_points)
    except (CalibrationError, InferenceError) as e:
        raise SystemExit(f'[infer] {e}')
    os.makedirs(osp.join(args.out, 'kitti'), exist_ok=True)
    if args.frame == 'ground':
        # not a .txt: the KITTI readers list DIR/kitti/*.txt as frames
        with open(osp.join(args.out, 'kitti', 'README.md'), 'w') as f:
            f.write(KITTI_README)
        print('[infer] --frame ground: results.json has ground-frame boxes; the KITTI files '
              f'in {osp.join(args.out, "kitti")} stay in the camera frame')
    elif inf.denorm is None and not args.plain_boxes:
        print('[infer] no --denorm: pictures show the plain yaw-only boxes')
    vis_dir = osp.join(args.out, 'vis')
    is_video = args.input.lower().endswith(VIDEO_EXT)
    writer = None
    all_results = {}
    for name, img in iter_frames(args.input, args.max_frames):
        res = inf([img], names=[name])[0]
        with open(osp.join(args.out, 'kitti', f'{name}.txt'), 'w') as f:
            f.write(''.join(line + '\n' for line in res['kitti_lines']))
        if args.frame == 'ground':
            frame_res = dict(frame='ground', boxes_3d=res['bboxes_3d_ground'].tolist(),
                             box_format=GROUND_BOX_FORMAT,
                             camera_to_ground=res['camera_to_ground'].tolist(),
                             denorm=inf.denorm.tolist())
        else:
            frame_res = dict(frame='camera', boxes_3d=res['bboxes_3d'].tolist(),
                             box_format=CAMERA_BOX_FORMAT)
        all_results[name] = dict(frame_res, scores=res['scores'].tolist(),
                                 labels=res['class_names'], bboxes_2d=res['bboxes'].tolist())
        paths = render_sample(vis_dir, name, img, inf.cam2img, pred_boxes=res['bboxes_3d'],
                              pred_scores=res['scores'], pred_labels=res['labels'],
                              score_thr=args.score_thr, class_names=inf.classes,
                              plane=inf.denorm, ground_aligned=not args.plain_boxes)
        if is_video:
            frame = cv2.imread(paths['boxes'])
            if writer is None:
                stem = osp.splitext(osp.basename(args.input))[0]
                writer = cv2.VideoWriter(osp.join(args.out, f'{stem}_pred.mp4'),
                                         cv2.VideoWriter_fourcc(*'mp4v'), 10,
                                         (frame.shape[1], frame.shape[0]))
            writer.write(frame)
        print(f'[infer] {name}: {len(res["scores"])} objects')
    if writer is not None:
        writer.release()
    with open(osp.join(args.out, 'results.json'), 'w') as f:
        json.dump(all_results, f, indent=1)
    print(f'[infer] {len(all_results)} frame(s) -> {args.out}')
    return all_results


if __name__ == '__main__':
    main()

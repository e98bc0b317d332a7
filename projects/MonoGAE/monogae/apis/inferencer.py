"""Inference for one fixed roadside camera, without a dataset or an info file.

    from monogae.apis import MonoGAEInferencer
    inf = MonoGAEInferencer('configs/monogae_r50.py', 'epoch_200.pth',
                            cam2img='calib/000000.txt', denorm='denorm/000000.txt')
    results = inf([bgr_image])     # list of dicts, one per image

The intrinsics and the plane belong to the original images; the test pipeline of the
config (resize to the network input, ...) rescales them, and the predictions come back
in the original camera and pixels.  With ``frame='ground'`` (needs ``denorm``) each
result also holds the boxes in the ground frame of the plane (``docs/conventions.md``:
origin the camera's foot on the plane, z up along its normal, x the camera's x on the
plane): ``[x, y, z, l, w, h, yaw]``, bottom centre, yaw about ground z from ground x.
"""
import copy
import os.path as osp

import numpy as np
import torch

from .calib import CalibrationError, read_cam2img, read_denorm


class InferenceError(RuntimeError):
    """A model, checkpoint or input that cannot be used for inference."""


FRAMES = ('camera', 'ground')
CAMERA_BOX_FORMAT = '[x, y, z, l, h, w, ry], bottom centre, camera frame (m, rad)'
GROUND_BOX_FORMAT = ('[x, y, z, l, w, h, yaw], bottom centre, ground frame (m, rad): origin '
                     'the camera\'s foot on the plane, z up (plane normal), x = camera x on '
                     'the plane, y = z cross x; yaw about z from x, counter-clockwise seen '
                     'from above')


def _as_cam2img(cam2img):
    if isinstance(cam2img, str):
        return read_cam2img(cam2img)
    from monogae.ground import as_cam2img
    try:
        return as_cam2img(cam2img)
    except ValueError as e:
        raise CalibrationError(str(e)) from None


def _as_denorm(denorm):
    if denorm is None:
        return None
    if isinstance(denorm, str):
        return read_denorm(denorm)
    from monogae.ground import normalize_plane
    try:
        return np.asarray(normalize_plane(np.asarray(denorm, dtype=np.float64)), np.float64)
    except ValueError as e:
        raise CalibrationError(f'denorm: {e}') from None


class MonoGAEInferencer:
    """Run a trained MonoGAE model on images of one camera.

    Args:
        config (str | Config): the model's config.
        checkpoint (str): the trained weights (mmengine checkpoint).
        cam2img: intrinsics of the original images: a 3x3/3x4/4x4 array or a calibration
            file (Rope3D ``P2:`` text or DAIR-V2X-I ``camera_intrinsic`` JSON).
        denorm: the ground plane ``(a, b, c, d)`` (array or ``denorm`` text/JSON file);
            used by the ground-map targets only, optional for inference.
        device (str): 'cpu' or 'cuda'.
        score_thr (float): predictions below are dropped.
        optimize (bool): apply ``model.optimize_for_inference()`` (conv-BN fusion,
            channels-last backbone; same results within float32 rounding, faster).
        amp (bool): CPU: the backbone and neck under bf16 autocast (the model's
            ``cnn_autocast='bf16'``; the transformer and heads stay float32: bf16's
            8-bit mantissa moves a normalised image coordinate by up to 1/256 of the
            image, metres of ground-plane depth); CUDA: the network under fp16
            autocast.  Faster where the CPU has bf16 units; results differ within
            that rounding.
        frame (str): 'camera' (default) or 'ground': also return the boxes in the
            ground frame of ``denorm`` (``bboxes_3d_ground``, see :meth:`__call__`);
            'ground' needs ``denorm``.
        camera_ground_points (str, optional): the cameras' ground points file of the
            training data (``{dataset}_camera_ground_points.pkl``, written by
            ``tools/create_data.py``), for models with ``ground_prior='camera_map'``:
            the points of this camera (found by ``cam2img`` and ``denorm``) give the
            prior of the plane map; a camera the file does not hold starts from the
            calibrated plane (warned once), and so does every camera when the config
            builds the prior (``GenerateCameraGroundPrior``, the small config) and no
            file is given (warned).
    """

    def __init__(self, config, checkpoint, cam2img, denorm=None, device='cpu',
                 score_thr=0.2, optimize=True, amp=False, frame='camera',
                 camera_ground_points=None):
        if frame not in FRAMES:
            raise InferenceError(f'frame: must be one of {FRAMES}, got {frame!r}')
        if frame == 'ground' and denorm is None:
            raise InferenceError("frame='ground' needs the ground plane (denorm)")
        from mmengine.config import Config
        from mmengine.dataset import Compose
        from mmengine.runner import load_checkpoint
        from mmdet3d.registry import MODELS
        from mmdet3d.utils import register_all_modules

        import monogae  # noqa: F401
        register_all_modules(init_default_scope=True)
        if isinstance(config, str):
            if not osp.isfile(config):
                raise InferenceError(f'config not found: {config}')
            config = Config.fromfile(config)
        self.cfg = config
        if not checkpoint or not osp.isfile(checkpoint):
            raise InferenceError(f'checkpoint not found: {checkpoint}')
        model_cfg = copy.deepcopy(config.model)
        self._strip_init(model_cfg)
        self.model = MODELS.build(model_cfg)
        try:
            ckpt = load_checkpoint(self.model, checkpoint, map_location='cpu',
                                   strict=False, logger='silent')
        except Exception as e:  # corrupt or foreign files
            raise InferenceError(f'checkpoint {checkpoint} cannot be loaded: '
                                 f'{type(e).__name__}: {e}') from None
        state = ckpt.get('state_dict', ckpt) if isinstance(ckpt, dict) else {}
        own = self.model.state_dict()
        matched = sum(1 for k in state if k in own and own[k].shape == state[k].shape)
        if matched < 0.9 * len(own):
            raise InferenceError(f'checkpoint {checkpoint} does not fit the model of the '
                                 f'config: {matched} of {len(own)} tensors match')
        self.model.to(device).eval()
        if optimize and hasattr(self.model, 'optimize_for_inference'):
            self.model.optimize_for_inference()
        self.device = device
        self.amp = bool(amp)
        if self.amp and not str(device).startswith('cuda'):
            self.model.cnn_autocast = 'bf16'  # the CNN only (see ``amp``)
        self.cam2img = _as_cam2img(cam2img)
        self.denorm = _as_denorm(denorm)
        self.frame = frame
        self.camera_to_ground = None
        if frame == 'ground':
            from monogae.ground import camera_to_ground_transform
            try:
                self.camera_to_ground = np.asarray(camera_to_ground_transform(self.denorm))
            except ValueError as e:
                raise CalibrationError(f'denorm: {e}') from None
        self.ground_points = None
        if camera_ground_points is not None:
            if self.denorm is None:
                raise InferenceError('camera_ground_points needs the ground plane (denorm)')
            from monogae.ground.camera_prior import (camera_key, load_camera_ground_points,
                                                     match_camera)
            try:
                cams = load_camera_ground_points(camera_ground_points)
            except (FileNotFoundError, ValueError) as e:
                raise InferenceError(str(e)) from None
            key = match_camera(cams, self.cam2img, self.denorm)
            if key is not None:
                self.ground_points = np.asarray(cams[key]['points'], np.float32)
            else:
                import logging

                from mmengine.logging import print_log
                print_log(f'MonoGAEInferencer: {camera_ground_points} has no ground points '
                          f'of this camera ({camera_key(self.cam2img, self.denorm)}): its '
                          'prior is the calibrated plane',
                          logger='current', level=logging.WARNING)
                self.ground_points = np.zeros((0, 3), np.float32)
        self.score_thr = score_thr
        pipeline = copy.deepcopy(config.test_dataloader.dataset.pipeline)
        if pipeline and 'Load' in pipeline[0]['type'] and 'Image' in pipeline[0]['type']:
            pipeline = pipeline[1:]  # images come as arrays
        if self.ground_points is None and any(
                t.get('type') == 'GenerateCameraGroundPrior' for t in pipeline):
            # the config builds the camera ground prior: without the training data's
            # ground points the camera's prior is its calibrated plane
            if self.denorm is None:
                raise InferenceError(
                    "the config's test pipeline builds the camera ground prior "
                    '(GenerateCameraGroundPrior), which needs the ground plane (denorm) '
                    'of the camera')
            import logging

            from mmengine.logging import print_log
            print_log('MonoGAEInferencer: no camera_ground_points given: the camera '
                      'ground prior of the config is the calibrated plane (pass the '
                      "training data's {dataset}_camera_ground_points.pkl for the ground "
                      "that the camera's annotations measured)",
                      logger='current', level=logging.WARNING)
            self.ground_points = np.zeros((0, 3), np.float32)
        self.pipeline = Compose(pipeline)
        self.classes = list(config.get('class_names', None) or
                            config.test_dataloader.dataset.get('metainfo', {}).get('classes', [])
                            or [])

    @staticmethod
    def _strip_init(cfg):
        """No pretrained-weight download at inference: the checkpoint has the weights."""
        if isinstance(cfg, dict):
            if cfg.get('init_cfg', None) is not None and \
                    cfg['init_cfg'].get('type') == 'Pretrained':
                cfg['init_cfg'] = None
            for v in cfg.values():
                MonoGAEInferencer._strip_init(v)
        elif isinstance(cfg, list):
            for v in cfg:
                MonoGAEInferencer._strip_init(v)

    def _prepare(self, img, idx, name):
        from mmdet3d.structures import Box3DMode, CameraInstance3DBoxes
        if img is None or not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3:
            raise InferenceError(f'{name}: expected an HxWx3 BGR image')
        results = dict(img=img, img_shape=img.shape[:2], ori_shape=img.shape[:2],
                       cam2img=self.cam2img.astype(np.float32).tolist(),
                       ori_cam2img=self.cam2img.astype(np.float32).tolist(),
                       img_path=name, sample_idx=idx, box_type_3d=CameraInstance3DBoxes,
                       box_mode_3d=Box3DMode.CAM)
        if self.denorm is not None:
            results['denorm'] = self.denorm.astype(np.float32)
        if self.ground_points is not None:
            results['ground_points'] = self.ground_points.copy()
        return self.pipeline(results)

    @torch.inference_mode()
    def __call__(self, images, names=None, batch_size=1):
        """Predict for a list of BGR images; returns one dict per image.

        Each dict: ``bboxes_3d`` (N, 7) bottom-centre camera boxes, ``scores`` (N,),
        ``labels`` (N,), ``class_names``, ``bboxes`` (N, 4) 2D boxes, ``kitti_lines``
        (camera frame, always), ``frame``; with ``frame='ground'`` also
        ``bboxes_3d_ground`` (N, 7) ``[x, y, z, l, w, h, yaw]`` in the ground frame
        (:func:`monogae.ground.camera_to_ground_boxes`) and ``camera_to_ground`` (4, 4).
        """
        from mmengine.dataset import pseudo_collate

        from monogae.evaluation.kitti_format import format_kitti_line
        if isinstance(images, np.ndarray) and images.ndim == 3:
            images = [images]
        names = names or [f'{i:06d}' for i in range(len(images))]
        out = []
        for s in range(0, len(images), batch_size):
            batch = [self._prepare(img, s + i, names[s + i])
                     for i, img in enumerate(images[s:s + batch_size])]
            if self.amp and str(self.device).startswith('cuda'):
                with torch.autocast('cuda', dtype=torch.float16):
                    samples = self.model.test_step(pseudo_collate(batch))
            else:
                samples = self.model.test_step(pseudo_collate(batch))
            for sample in samples:
                out.append(self._to_dict(sample, format_kitti_line))
        return out

    def export_torchscript(self, path, image=None, ori_shape=(1080, 1920), atol=1e-3):
        """Trace the network for this camera and ``image``'s size (or ``ori_shape``
        (H, W) of the original frames) into a TorchScript file; see
        :mod:`monogae.apis.export` for what the graph contains.

        Returns ``(traced module, max abs difference from the eager model, data)``,
        ``data`` being the collated example the graph was traced and checked on.
        """
        from mmengine.dataset import pseudo_collate

        from .export import export_torchscript
        if image is None:
            h, w = (int(v) for v in ori_shape)
            if h <= 0 or w <= 0:
                raise InferenceError(f'export: invalid image size {ori_shape}')
            image = np.zeros((h, w, 3), np.uint8)
        data = pseudo_collate([self._prepare(image, 0, 'export')])
        traced, diff = export_torchscript(self.model, data, path, atol=atol)
        return traced, diff, data

    def _to_dict(self, sample, format_kitti_line):
        from ..models.head import threshold_scores
        p3 = sample.pred_instances_3d
        keep = (threshold_scores(p3) >= self.score_thr).cpu().numpy()
        boxes = p3.bboxes_3d.tensor.float().cpu().numpy()[keep]  # (bf16 under amp)
        scores = p3.scores_3d.float().cpu().numpy()[keep]
        labels = p3.labels_3d.cpu().numpy()[keep]
        if 'pred_instances' in sample and len(sample.pred_instances.bboxes) == len(keep):
            b2d = sample.pred_instances.bboxes.float().cpu().numpy()[keep]
        else:
            b2d = np.zeros((len(boxes), 4), np.float32)
        names = [self.classes[int(l)] if int(l) < len(self.classes) else str(int(l))
                 for l in labels]
        lines = []
        for n, b, bb, s in zip(names, boxes, b2d, scores):
            x, y, z, l, h, w, ry = [float(v) for v in b]
            alpha = ry - np.arctan2(x, z)
            alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
            lines.append(format_kitti_line(n, 0.0, 0, alpha, bb.tolist(), [l, h, w],
                                           [x, y, z], ry, score=float(s)))
        res = dict(bboxes_3d=boxes, scores=scores, labels=labels, class_names=names,
                   bboxes=b2d, kitti_lines=lines, sample=sample, frame=self.frame)
        if self.frame == 'ground':
            from monogae.ground import camera_to_ground_boxes
            res['bboxes_3d_ground'] = camera_to_ground_boxes(boxes.astype(np.float64),
                                                             self.denorm)
            res['camera_to_ground'] = self.camera_to_ground.copy()
        return res

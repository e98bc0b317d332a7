"""A hook that writes the pictures of ``render_sample`` during validation and testing."""
import os.path as osp

import numpy as np
from mmengine.hooks import Hook
from mmdet3d.registry import HOOKS

from .sample import render_sample


def _get(sample, *names):
    for n in names:
        if hasattr(sample, n):
            return getattr(sample, n)
        if n in sample.metainfo:
            return sample.metainfo[n]
    return None


def original_plane(metainfo):
    """Ground plane ``(4,)`` float64 of the **original** image's camera, or None.

    ``metainfo['denorm']`` is the plane of the network input: mirrored (``a -> -a``)
    when ``metainfo['flip']`` and moved by ``cam_perturbation`` (``p' = R p + t``) after
    an ``ExtrinsicPerturbation``.  The predictions (``pred_instances_3d``) and
    ``eval_ann_info`` are in the original camera (the detector undoes the flip first,
    then the perturbation), so the plane is mapped back in the same order.  Resizing
    and padding do not change it (it is metric).
    """
    from monogae.ground import normalize_plane, transform_plane
    denorm = metainfo.get('denorm') if hasattr(metainfo, 'get') else None
    if denorm is None:
        return None
    if hasattr(denorm, 'detach'):
        denorm = denorm.detach().cpu().numpy()
    try:
        plane = np.array(normalize_plane(np.asarray(denorm, np.float64).reshape(4),
                                         field="metainfo['denorm']"), dtype=np.float64)
    except ValueError:
        return None
    if metainfo.get('flip', False):
        plane[0] = -plane[0]
    pert = metainfo.get('cam_perturbation')
    if pert is not None:
        pert = np.asarray(pert, dtype=np.float64).reshape(4, 4)
        plane = np.asarray(transform_plane(plane, np.linalg.inv(pert)), np.float64)
    return plane


def _target_ground_map(sample, gt_boxes, grid):
    """The refined ground-map target of a test frame (no target is packed at test time):
    computed from the frame's plane and the evaluation boxes, on the predicted grid."""
    from monogae.ground import refined_ground_map
    denorm, cam2img = _get(sample, 'denorm'), _get(sample, 'cam2img')
    shape = _get(sample, 'pad_shape') or _get(sample, 'img_shape')
    if denorm is None or cam2img is None or shape is None or _get(sample, 'flip'):
        return None, None
    bottoms = np.zeros((0, 3))
    if gt_boxes is not None and len(gt_boxes):
        t = gt_boxes.tensor if hasattr(gt_boxes, 'tensor') else gt_boxes
        bottoms = np.asarray(t)[:, :3]
    stride = int(round(shape[0] / grid[0]))
    try:
        m, mask, _ = refined_ground_map(np.asarray(cam2img), np.asarray(denorm), bottoms,
                                        shape[:2], stride=stride)
    except ValueError:
        return None, None
    if m.shape[:2] != grid:
        return None, None
    return np.moveaxis(m, -1, 0), mask


@HOOKS.register_module()
class MonoGAEVisualizationHook(Hook):
    """Draw predictions (and GT, ground maps, ground attention when present).

    Args:
        draw (bool): draw at all (``tools/test.py --show-dir`` sets it).
        interval (int): draw every ``interval``-th batch.
        max_frames (int): at most this many frames per run.
        score_thr (float): minimum score of drawn predictions.
        ground_aligned (bool): draw the boxes upright on the frame's ground plane (the
            original image's plane, see :func:`original_plane`) and the bird's-eye view
            in the ground frame (default); False draws the plain yaw-only boxes
            (``tools/test.py --show-dir DIR --cfg-options
            default_hooks.visualization.ground_aligned=False``).
        test_out_dir (str): output folder (relative paths are under the run's log dir).
        show (bool): accepted for the mmdet3d command line; pictures are only written.
    """
    priority = 'NORMAL'

    def __init__(self, draw=False, interval=1, max_frames=8, score_thr=0.2,
                 test_out_dir='vis', show=False, wait_time=0.0, ground_aligned=True):
        self.draw = draw
        self.ground_aligned = bool(ground_aligned)
        self.interval = interval
        self.max_frames = max_frames
        self.score_thr = score_thr
        self.test_out_dir = test_out_dir
        self._count = 0

    def before_val(self, runner):
        self._count = 0

    before_test = before_val

    def _out_dir(self, runner, mode):
        if osp.isabs(self.test_out_dir):
            return osp.join(self.test_out_dir, mode) if mode == 'val' else self.test_out_dir
        return osp.join(runner.log_dir, self.test_out_dir, mode)

    def _draw_batch(self, runner, batch_idx, outputs, mode):
        if not self.draw or batch_idx % self.interval:
            return
        import mmcv
        classes = _class_names(runner, mode)
        for sample in outputs:
            if self._count >= self.max_frames:
                return
            img_path = _get(sample, 'img_path')
            if isinstance(img_path, (list, tuple)):
                img_path = img_path[0]
            if img_path is None or not osp.exists(img_path):
                continue
            img = mmcv.imread(img_path)
            cam2img = _get(sample, 'ori_cam2img')
            if cam2img is None:
                cam2img = _get(sample, 'cam2img')
            pred = sample.pred_instances_3d
            from ..models.head import threshold_scores
            order = np.argsort(-pred.scores_3d.detach().cpu().numpy()) \
                if len(pred.scores_3d) else np.zeros(0, int)
            gt_boxes = None
            ann = _get(sample, 'eval_ann_info')
            if isinstance(ann, dict) and ann.get('gt_bboxes_3d') is not None:
                gt_boxes = ann['gt_bboxes_3d']
            attn = _get(sample, 'pred_ground_attn')
            if attn is None or len(attn) == 0:
                attn = _get(sample, 'query_ground_attn')
            grid = None
            pred_map = _get(sample, 'pred_ground_map')
            if pred_map is not None:
                grid = tuple(pred_map.shape[-2:])
            if attn is not None:
                attn = attn.detach().cpu().numpy()[order[:len(attn)]] \
                    if len(order) and len(attn) >= len(order) else attn
            gt_map, gt_mask = _get(sample, 'gt_ground_map'), _get(sample, 'gt_ground_mask')
            if gt_map is None and pred_map is not None and pred_map.shape[0] == 4:
                gt_map, gt_mask = _target_ground_map(sample, gt_boxes, tuple(pred_map.shape[-2:]))
            name = osp.splitext(osp.basename(img_path))[0]
            render_sample(self._out_dir(runner, mode), name, img, cam2img,
                          pred_boxes=pred.bboxes_3d.tensor[order],
                          # the class probability is shown and thresholded (the 3D score
                          # may also hold the depth confidence); boxes in 3D-score order
                          pred_scores=threshold_scores(pred)[order],
                          pred_labels=pred.labels_3d[order], gt_boxes=gt_boxes,
                          pred_ground_map=pred_map, gt_ground_map=gt_map,
                          gt_ground_mask=gt_mask,
                          ground_attn=attn, attn_grid=grid, score_thr=self.score_thr,
                          class_names=classes,
                          plane=original_plane(sample.metainfo) if self.ground_aligned
                          else None, ground_aligned=self.ground_aligned)
            self._count += 1

    def after_val_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        self._draw_batch(runner, batch_idx, outputs or [], 'val')

    def after_test_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        self._draw_batch(runner, batch_idx, outputs or [], 'test')


def _class_names(runner, mode):
    """Class names of the dataset being drawn: the runner's ``dataset_meta``, else the
    metainfo of the ``mode`` loop's dataset; None when neither has them."""
    meta = getattr(runner, 'dataset_meta', None) or {}
    if meta.get('classes'):
        return meta['classes']
    try:
        loop = runner.test_loop if mode == 'test' else runner.val_loop
        return loop.dataloader.dataset.metainfo.get('classes')
    except AttributeError:  # no such loop, or a loop without a dataset
        return None

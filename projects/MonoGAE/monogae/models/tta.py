"""Test-time augmentation: the image and its horizontal flip, predictions merged.

A monocular detector's errors on an image and on its mirror image are partly
independent (the features of a flipped car are not the mirrored features of the car);
averaging the two views' boxes reduces the depth and centre noise, and a box that only
one view finds keeps half its score (a likely false positive ranks lower).

* :func:`flip_tta_pipeline` turns a test pipeline into one that yields both views
  (mmcv's ``TestTimeAug``): ``RandomFlipMono3D`` with ``flip_ratio`` 0 and 1 right
  before the first step that must follow the augmentations (the camera ground prior,
  the packing), so every camera parameter, the calibrated plane and the prior follow
  the flip exactly as in training.
* :class:`MonoGAETTAModel` (mmengine's ``BaseTTAModel``) runs the detector on each
  view; every view's predictions are already in the original image and camera (the
  head undoes the flip, see :func:`monogae.models.coder.boxes_to_original`), and
  :func:`merge_views` merges them per image.
* :func:`flip_tta_config` applies both to a runner config (``tools/test.py --tta``,
  ``tools/analyze_errors.py --tta``).

Merging (per image, :func:`merge_views`): predictions of the first view are matched
to those of each other view of the same class by 2D IoU (>= ``iou_thr``, greedy by
score); a matched group takes the mean of its bottom centres, sizes, 2D boxes, scores
and depth candidates, and the circular mean of its headings (the first view's
heading where two headings lie more than 90 deg apart: a front/back flip is not
averaged); an unmatched prediction keeps its box with its score divided by the
number of views.
"""
import copy
import math
from typing import List, Optional, Sequence

import torch
from mmdet.structures.bbox import bbox_overlaps
from mmdet3d.registry import MODELS
from mmdet3d.structures import CameraInstance3DBoxes
from mmengine.model import BaseTTAModel
from mmengine.structures import InstanceData

__all__ = ['MonoGAETTAModel', 'merge_views', 'flip_tta_pipeline', 'flip_tta_config']

# pipeline steps that must see the final (flipped) image and camera
_AFTER_AUGMENTATION = ('GenerateCameraGroundPrior', 'PackMonoGAEInputs')
# per-prediction fields averaged over a matched group (besides the box and scores)
_MEAN_FIELDS = ('depth_log_var', 'depth_direct', 'depth_ground', 'depth_corners')
# per-prediction scores: the sum over the views / the number of views (0 where a view
# has no match)
_SCORE_FIELDS = ('scores_3d', 'cls_scores')


def _step_type(step) -> str:
    return str(step.get('type', '')).split('.')[-1]


def flip_tta_pipeline(test_pipeline: Sequence[dict]) -> List[dict]:
    """``test_pipeline`` (list of transform configs) with the flip views inserted
    before its first step among ``GenerateCameraGroundPrior`` / ``PackMonoGAEInputs``:
    the steps from there on run on each view inside ``mmcv.TestTimeAug``."""
    steps = [copy.deepcopy(dict(s)) for s in test_pipeline]
    idx = next((i for i, s in enumerate(steps) if _step_type(s) in _AFTER_AUGMENTATION),
               None)
    if idx is None:
        raise ValueError('flip_tta_pipeline: the test pipeline has no PackMonoGAEInputs '
                         f'step (steps: {[_step_type(s) for s in steps]})')
    if any(_step_type(s) in ('RandomFlipMono3D', 'TestTimeAug') for s in steps):
        raise ValueError('flip_tta_pipeline: the test pipeline flips already')
    views = [dict(type='RandomFlipMono3D', flip_ratio=0.0),
             dict(type='RandomFlipMono3D', flip_ratio=1.0)]
    tta = dict(type='mmcv.TestTimeAug',
               transforms=[views] + [[s] for s in steps[idx:]])
    return steps[:idx] + [tta]


def flip_tta_config(cfg, iou_thr: float = 0.5):
    """Adapt a runner config in place (and return it) for flip test-time augmentation:
    the test dataloader's pipeline through :func:`flip_tta_pipeline`, the model
    wrapped in :class:`MonoGAETTAModel` (checkpoints load into the wrapped model)."""
    if cfg.model.get('type') == 'MonoGAETTAModel':
        return cfg
    ds = cfg.test_dataloader.dataset
    ds.pipeline = flip_tta_pipeline(ds.pipeline)
    cfg.model = dict(type='MonoGAETTAModel', module=cfg.model, iou_thr=iou_thr)
    return cfg


def _match(ref: InstanceData, ref2d: InstanceData, other: InstanceData,
           other2d: InstanceData, iou_thr: float) -> torch.Tensor:
    """(N,) index into ``other`` of each ``ref`` prediction's match, -1 if none
    (same label, 2D IoU >= ``iou_thr``, greedy in descending ``ref`` score)."""
    n, m = len(ref2d.bboxes), len(other2d.bboxes)
    out = torch.full((n,), -1, dtype=torch.long)
    if n == 0 or m == 0:
        return out
    iou = bbox_overlaps(ref2d.bboxes.float(), other2d.bboxes.float())
    iou = iou.masked_fill(ref.labels_3d[:, None] != other.labels_3d[None], -1.0)
    taken = torch.zeros(m, dtype=torch.bool)
    for i in torch.argsort(ref.scores_3d, descending=True).tolist():
        cand = iou[i].masked_fill(taken, -1.0)
        j = int(cand.argmax())
        if float(cand[j]) >= iou_thr:
            out[i] = j
            taken[j] = True
    return out


def merge_views(views3d: List[InstanceData], views2d: List[InstanceData],
                iou_thr: float = 0.5):
    """Merge one image's predictions of several views (module docstring).

    Args:
        views3d: per view ``InstanceData(bboxes_3d, scores_3d, labels_3d, ...)`` in the
            original camera (the first view is the reference).
        views2d: per view ``InstanceData(bboxes, scores, labels)`` in original pixels,
            aligned with ``views3d``.
    Returns:
        ``(InstanceData 3D, InstanceData 2D)`` of the merged predictions: the groups
        led by the first view's predictions, then the other views' unmatched ones.
    """
    nv = len(views3d)
    if nv == 0 or nv != len(views2d):
        raise ValueError(f'merge_views: {len(views3d)} 3D and {len(views2d)} 2D views')
    ref, ref2d = views3d[0], views2d[0]
    n = len(ref2d.bboxes)
    boxes = [ref.bboxes_3d.tensor[:, :7].float()]
    box2d = [ref2d.bboxes.float()]
    scores = {k: [getattr(ref, k).float()] for k in _SCORE_FIELDS if k in ref}
    fields = {k: [getattr(ref, k).float()] for k in _MEAN_FIELDS if k in ref}
    hit_masks = [torch.ones(n, dtype=torch.bool)]
    extra = []  # unmatched predictions of the other views: (view, index)
    for v in range(1, nv):
        o, o2d = views3d[v], views2d[v]
        idx = _match(ref, ref2d, o, o2d, iou_thr)
        hit = idx >= 0
        take = idx.clamp(min=0)
        t = o.bboxes_3d.tensor[:, :7].float()
        zeros = torch.zeros_like(boxes[0])
        boxes.append(torch.where(hit[:, None], t[take], zeros) if len(t) else zeros)
        z2 = torch.zeros_like(box2d[0])
        box2d.append(torch.where(hit[:, None], o2d.bboxes.float()[take], z2)
                     if len(t) else z2)
        z1 = torch.zeros(n)
        for k in scores:
            val = getattr(o, k, None)
            scores[k].append(torch.where(hit, val.float()[take], z1)
                             if val is not None and len(t) else z1)
        for k in fields:
            val = getattr(o, k, None)
            fields[k].append(torch.where(hit, val.float()[take], z1)
                             if val is not None and len(t) else z1)
        hit_masks.append(hit)
        matched = set(idx[hit].tolist())
        extra += [(v, j) for j in range(len(t)) if j not in matched]
    out3, out2 = InstanceData(), InstanceData()
    if n:
        hits = torch.stack(hit_masks)  # (V, N) which views take part in each group
        w = hits.float()
        count = w.sum(0)
        stack = torch.stack(boxes)  # (V, N, 7)
        mean = (stack[..., :6] * w[..., None]).sum(0) / count[:, None]
        yaw0 = stack[0, :, 6]
        dyaw = torch.atan2(torch.sin(stack[..., 6] - yaw0), torch.cos(stack[..., 6] - yaw0))
        keep = (dyaw.abs() <= math.pi / 2) & hits  # front/back flips are not averaged
        wy = keep.float()
        yaw = yaw0 + (dyaw * wy).sum(0) / wy.sum(0).clamp(min=1.0)
        yaw = torch.atan2(torch.sin(yaw), torch.cos(yaw))
        merged = torch.cat([mean, yaw[:, None]], -1)
        m2d = (torch.stack(box2d) * w[..., None]).sum(0) / count[:, None]
        msc = {k: torch.stack(v).sum(0) / nv for k, v in scores.items()}
        mf = {}
        for k, vals in fields.items():  # NaN-aware means over the group
            vv = torch.stack(vals)
            ok = hits & torch.isfinite(vv)
            mf[k] = torch.where(ok.any(0), (torch.nan_to_num(vv) * ok).sum(0) /
                                ok.sum(0).clamp(min=1), torch.full_like(vv[0], float('nan')))
    else:
        merged, m2d = boxes[0], box2d[0]
        msc = {k: v[0] for k, v in scores.items()}
        mf = {k: v[0] for k, v in fields.items()}
    labels = ref.labels_3d
    # the other views' unmatched predictions, at 1 / nv of their score
    for v, j in extra:
        o, o2d = views3d[v], views2d[v]
        merged = torch.cat([merged, o.bboxes_3d.tensor[j:j + 1, :7].float()])
        m2d = torch.cat([m2d, o2d.bboxes[j:j + 1].float()])
        labels = torch.cat([labels, o.labels_3d[j:j + 1]])
        for k in msc:
            val = getattr(o, k, None)
            add = val[j:j + 1].float() / nv if val is not None else torch.zeros(1)
            msc[k] = torch.cat([msc[k], add])
        for k in mf:
            val = getattr(o, k, None)
            add = val[j:j + 1].float() if val is not None else torch.full((1,), float('nan'))
            mf[k] = torch.cat([mf[k], add])
    order = torch.argsort(msc['scores_3d'], descending=True)
    out3.bboxes_3d = CameraInstance3DBoxes(merged[order], box_dim=7,
                                           origin=(0.5, 1.0, 0.5))
    for k, v in msc.items():
        setattr(out3, k, v[order])
    out3.labels_3d = labels[order]
    for k, v in mf.items():
        setattr(out3, k, v[order])
    out2.bboxes = m2d[order]
    out2.scores = msc['scores_3d'][order]
    out2.labels = labels[order]
    return out3, out2


@MODELS.register_module()
class MonoGAETTAModel(BaseTTAModel):
    """The detector on every view of :func:`flip_tta_pipeline`, merged per image by
    :func:`merge_views` (module docstring).

    Args:
        module (dict | nn.Module): the detector.
        iou_thr (float): 2D IoU of a match between views.
    """

    def __init__(self, module, iou_thr: float = 0.5,
                 data_preprocessor: Optional[dict] = None) -> None:
        if isinstance(module, dict):
            module = MODELS.build(module)
        super().__init__(module=module, data_preprocessor=data_preprocessor)
        if not 0.0 < float(iou_thr) <= 1.0:
            raise ValueError(f'MonoGAETTAModel: iou_thr must lie in (0, 1], got {iou_thr}')
        self.iou_thr = float(iou_thr)

    def merge_preds(self, data_samples_list):
        """Per image, the list of its views' data samples -> one merged sample (the
        first view's sample, its predictions replaced)."""
        merged = []
        for views in data_samples_list:
            out3, out2 = merge_views([v.pred_instances_3d.cpu() for v in views],
                                     [v.pred_instances.cpu() for v in views],
                                     self.iou_thr)
            sample = views[0]
            sample.pred_instances_3d = out3
            sample.pred_instances = out2
            merged.append(sample)
        return merged

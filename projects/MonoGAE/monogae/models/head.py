"""MonoGAE detection head: per-query predictions, Hungarian matching, losses, decoding.

Per query and decoder layer (MonoDETR's conventions where the paper is silent):

* class logits (sigmoid / focal loss), ``num_classes``;
* 2D branch (MLP, 6 outputs): ``(du, dv)`` refine the layer's reference centre
  (``center = sigmoid(du, dv + inverse_sigmoid(reference))``) = projected 3D gravity
  centre normalised by the input size; ``sigmoid(l, r, t, b)`` = 2D box extents around
  it normalised by (W, W, H, H);
* depth (MLP, 2 outputs): ``depth = 1 / sigmoid(x) - 1`` metres and a log-variance for
  the Laplacian uncertainty loss.  With ``depth_from_ground`` the depth is, as in
  MonoDETR, the mean of several estimates: the direct one and the ground-plane depth of
  the query (the ray through the predicted projected centre meets the ground plane at
  that pixel raised to the plane of gravity centres, ``-n_y h / 2`` for a box of height
  ``h`` upright in the camera's y; Eq. 5 of the paper).  The plane comes from the
  ground predictor's plane map sampled at the centre (``'pred'``; MonoDETR samples its
  predicted depth map there instead) or from the frame's calibrated plane ``denorm``
  (``'denorm'``);
* 3D size (MLP, 3 outputs): residual ``(l, h, w)`` added to the class mean size
  (class of the matched ground truth in training, predicted class at test time);
* heading (MLP, 2 * num_bins outputs): bin logits and per-bin residuals of the
  observation angle alpha (bins centred at ``k * 2 pi / num_bins``);
* keypoints (``with_keypoints``; MLP, 16 outputs): the projections of the 8 box corners
  as offsets from the projected gravity centre, normalised by (W, H), an auxiliary
  L1 target (``loss_kpt``, corners in front of the camera only) that gives the shared
  features the box's image geometry point by point (MonoFlex / RTM3D supervise the
  same keypoints).

Training: mmdet's ``HungarianAssigner`` per image and decoder layer with focal-class,
2D-box L1, GIoU and projected-centre L1 costs; losses (weights from the config; the
issue's order: class 2, 2D size 10, projected centre 5, GIoU 2, 3D size 1, angle 1,
depth 1 -- MonoDETR uses 5 for the 2D size and 10 for the centre) on the last layer
(``loss_*``) and on each intermediate layer (``d{i}.loss_*``), averaged over the number
of matched queries of the batch.

Test: top-k over (query, class) scores, score threshold, back-projection of the
projected centre + depth with the input's ``cam2img``, ``ry`` from alpha, flip undone,
2D boxes mapped to the original image through ``scale_factor`` (see ``coder.py``).
"""
import math
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from mmengine.model import bias_init_with_prob
from mmdet.models.layers.transformer import MLP, inverse_sigmoid
from mmdet.utils import reduce_mean
from mmdet3d.registry import MODELS, TASK_UTILS
from mmdet3d.structures import CameraInstance3DBoxes, points_cam2img
from mmengine.logging import print_log
from mmengine.model import BaseModule
from mmengine.structures import InstanceData
from torch import Tensor, nn

from .hybrid import repeat_targets
from .coder import (as_cam2img_tensor, bin_to_angle, boxes_to_original,
                    center_lrtb_to_xyxy, decode_boxes, depth_to_logit, encode_targets)

__all__ = ['MonoGAEHead', 'scale_grad', 'threshold_scores', 'keypoint_targets',
           'center_weights_by_depth']


def keypoint_targets(boxes_3d: Tensor, centers_2d: Tensor, cam2img: Tensor,
                     img_shape: Sequence[int], min_depth: float = 0.1
                     ) -> Tuple[Tensor, Tensor]:
    """The 8 corners of camera boxes projected to the image, as offsets from the
    projected gravity centres.

    Args:
        boxes_3d: (N, 7) bottom-centre boxes ``[x, y, z, l, h, w, ry]`` in the camera
            frame of the network input (x right, y down, z forward; metres).
        centers_2d: (N, 2) projected gravity centres (input pixels).
        cam2img: (4, 4) intrinsics of the network input.
        img_shape: ``(H, W)`` of the network input.
    Returns:
        ``kpt`` (N, 16): ``(du_0, dv_0, ..., du_7, dv_7)`` normalised by (W, H), in
        mmdet3d's corner order of :attr:`CameraInstance3DBoxes.corners`; ``valid``
        (N, 8) bool: the corner lies at least ``min_depth`` in front of the camera
        (others get offset 0 and no loss).
    """
    n = boxes_3d.shape[0]
    if n == 0:
        empty = torch.zeros((0, 8), dtype=torch.bool, device=boxes_3d.device)
        return boxes_3d.new_zeros((0, 16)), empty
    corners = CameraInstance3DBoxes(boxes_3d, box_dim=7, origin=(0.5, 1.0, 0.5)).corners
    uvz = points_cam2img(corners.reshape(-1, 3), cam2img, with_depth=True)
    valid = uvz[:, 2] >= min_depth
    uv = uvz[:, :2]
    h, w = float(img_shape[0]), float(img_shape[1])
    off = (uv.reshape(n, 8, 2) - centers_2d[:, None, :]) / uv.new_tensor([w, h])
    valid = valid.reshape(n, 8)
    off = torch.where(valid[..., None], off, torch.zeros_like(off))
    return off.reshape(n, 16), valid


def center_weights_by_depth(depth: Tensor, exponents: Sequence[float],
                            clip: Tuple[float, float] = (0.2, 5.0)) -> Tensor:
    """Per-object weights (P, 2) of the projected centre's L1 loss from the objects'
    true depths ``depth`` (P,) (metres): ``(z / z0) ** p`` for ``p`` = ``exponents``
    (u, v), ``z0 ** p`` the mean of ``z ** p`` over the P objects (the loss keeps its
    scale, redistributed over the objects), clipped to ``clip``.

    A pixel of u moves an object sideways by ``z / f`` metres, a pixel of v moves its
    ground-plane depth by about ``z**2 / (f h)`` (``h`` the camera's height above the
    ground): exponents ``(1, 2)`` weigh each object's centre error by what it costs
    in metres.  Empty input gives an empty (0, 2) tensor.
    """
    p = depth.new_tensor([float(e) for e in exponents])  # (2,)
    if depth.numel() == 0:
        return depth.new_zeros((0, 2))
    zp = depth.clamp(min=0.5)[:, None] ** p[None]  # (P, 2)
    return (zp / zp.mean(0, keepdim=True).clamp(min=1e-6)).clamp(*clip)


def threshold_scores(instances) -> Tensor:
    """The scores a detection threshold applies to: the class probability
    ``cls_scores`` when the predictions have it (``scores_3d`` may also hold the depth
    confidence, ``test_cfg.depth_score``, which ranks boxes for the AP but is not a
    probability of an object), else ``scores_3d``."""
    return instances.cls_scores if 'cls_scores' in instances else instances.scores_3d

# test_cfg.depth_output: the depth of the output boxes (MonoGAEHead)
DEPTH_OUTPUTS = ('fused', 'corners', 'ground', 'direct')

# KITTI-style mean sizes (l, h, w) in metres
_DEFAULT_MEAN_SIZE = {
    'Car': (3.88, 1.53, 1.63), 'Van': (5.08, 2.21, 1.90), 'Truck': (10.1, 3.25, 2.59),
    'Big_Vehicle': (9.0, 3.0, 2.5), 'Bus': (11.0, 3.2, 2.7),
    'Pedestrian': (0.84, 1.76, 0.66), 'Cyclist': (1.76, 1.74, 0.60),
}


def _default_assigner() -> dict:
    return dict(
        type='mmdet.HungarianAssigner',
        match_costs=[
            dict(type='mmdet.FocalLossCost', weight=2.0),
            dict(type='mmdet.BBoxL1Cost', weight=5.0, box_format='xyxy'),
            dict(type='mmdet.IoUCost', iou_mode='giou', weight=2.0),
            dict(type='mmdet3d.Center2DL1Cost', weight=10.0),
        ])


def scale_grad(x: Tensor, scale: float) -> Tensor:
    """``x`` in the forward pass, ``scale`` times its gradient in the backward pass
    (``scale = 0``: ``x.detach()``)."""
    if scale == 0:
        return x.detach()
    if scale == 1:
        return x
    d = x.detach()
    return d + scale * (x - d)


@MODELS.register_module()
class MonoGAEHead(BaseModule):
    """MonoGAE head (see the module docstring).

    Args:
        num_classes (int): object classes.
        embed_dims (int): decoder channels.
        num_pred_layer (int): decoder layers (one branch set per layer; set by the
            detector from its decoder).
        with_box_refine (bool): centre of layer i relative to reference i (refined)
            instead of the initial reference.
        num_angle_bins (int): heading bins (12).
        mean_size (Sequence[Sequence[float]]): per class ``(l, h, w)``; default from
            ``class_names`` or 1 m cubes.
        class_names (Sequence[str], optional): used for default mean sizes.
        depth_bias_init (float): initial depth (metres) of the depth branch.
        depth_from_ground (str, optional): None (direct depth only), ``'pred'`` (also the
            ground-plane depth from the predicted plane map, falling back to
            ``'denorm'`` when the model has no plane map) or ``'denorm'``.
        ground_stride (int): stride of the plane map on the (padded) input.
        refine_proposals (bool): with a ``DenseProposalHead`` (query selection), every
            decoder layer predicts its class logits, 2D extents, depth (logit and
            log-variances), size residual and heading bins as residuals on the dense
            prediction of the query's selected cell (detached), as it already does for
            the projected centre: the decoder starts from the dense head's boxes and
            refines them instead of learning every attribute anew from the query
            content.  The residual layers start at zero.
        with_keypoints (bool): predict and supervise the 8 projected box corners
            (module docstring); auxiliary, the decoded boxes do not use them.
        depth_from_corners (bool): with ``with_keypoints`` and ``depth_from_ground``, a
            third depth candidate: the ground-plane depth of the 4 predicted bottom
            corners (:meth:`corner_ground_depth`), with its own log-variance and
            Laplacian loss, in the uncertainty-weighted ensemble.
        center_depth_weighting (Sequence[float], optional): exponents ``(p_u, p_v)``
            of per-object weights of the projected centre's loss by the object's true
            depth (:func:`center_weights_by_depth`; ``(1, 2)``: each centre error
            weighed by what it costs in metres, laterally and through the ground
            plane), in this head and the dense head.  None: every object alike.
        center_depth_grad (float): the share of the ground-plane depth losses' gradient
            that reaches the projected centre (and, with ``depth_from_corners``, the
            keypoints) through the ray-plane intersection: 0 (default) detaches them;
            ``s > 0`` passes ``s`` times the gradient (:func:`scale_grad`), so the depth
            losses, which weigh a centre error by what it costs in metres, also train
            the centre.  The height and the plane map stay detached.
        iou_center_grad (float): the share of the 2D IoU loss's gradient that reaches
            the projected centre (the 2D box is ``centre -/+ (l, r, t, b)``).  1: all
            (MonoDETR); 0: the IoU loss trains the extents only and the centre learns
            from its own loss alone (an option; docs/learning.md, twenty-first
            session).
        with_quality (bool): a quality branch per decoder layer predicts the 3D IoU of
            each query's decoded box with its matched object (:meth:`matched_iou_3d`,
            the target detached; ``loss_quality``, a sigmoid cross-entropy with the
            IoU as soft label, on the matched queries only, as FCOS's centerness and
            IoU-Net's IoU branch); at test time the scores are multiplied by the
            predicted quality (``test_cfg.quality_score``, default True): 3D boxes
            are ranked by how well they are placed, which the class score alone does
            not know.
        loss_* (dict): loss configs (``loss_kpt``: the keypoints', ``loss_quality``:
            the quality branch's).
        train_cfg (dict): ``assigner``.
        test_cfg (dict): ``max_per_img`` (top-k), ``score_thr``;
            ``depth_score`` (bool or float, default False): multiply each score by the
            depth confidence ``exp(-s * sigma)``, ``sigma = exp(depth_log_var)`` the
            Laplacian scale in metres, ``s`` = 1 for True, else the number (GUPNet / MonoDLE rank 3D boxes this way; the class
            probability stays in ``cls_scores``, see :func:`threshold_scores`);
            ``nms_iou_thr`` (float, optional): per-class NMS of the decoded 2D boxes
            (duplicates of one object among the queries); ``quality_score`` (bool,
            default True): with ``with_quality``, scores x the predicted 3D IoU;
            ``depth_output`` (default ``'fused'``): the depth of the output boxes, the
            fused depth or one candidate (``'corners'``, ``'ground'``, ``'direct'``),
            which replaces the fused depth wherever it is finite and positive (a box
            moves along the ray of its projected centre; its observation angle, size
            and score are kept).  ``'corners'`` needs ``with_keypoints`` and
            ``depth_from_ground``, ``'ground'`` the latter.
    """

    def __init__(self,
                 num_classes: int = 3,
                 embed_dims: int = 256,
                 num_pred_layer: int = 3,
                 with_box_refine: bool = True,
                 num_angle_bins: int = 12,
                 mean_size: Optional[Sequence[Sequence[float]]] = None,
                 class_names: Optional[Sequence[str]] = None,
                 depth_bias_init: float = 30.0,
                 depth_from_ground: Optional[str] = None,
                 ground_stride: int = 16,
                 refine_proposals: bool = False,
                 with_keypoints: bool = False,
                 depth_from_corners: bool = False,
                 center_depth_weighting: Optional[Sequence[float]] = None,
                 center_depth_grad: float = 0.0,
                 iou_center_grad: float = 1.0,
                 with_quality: bool = False,
                 loss_quality: dict = dict(type='mmdet.CrossEntropyLoss', use_sigmoid=True,
                                           loss_weight=1.0),
                 loss_cls: dict = dict(type='mmdet.FocalLoss', use_sigmoid=True, gamma=2.0,
                                       alpha=0.25, loss_weight=2.0),
                 loss_bbox: dict = dict(type='mmdet.L1Loss', loss_weight=10.0),
                 loss_center: dict = dict(type='mmdet.L1Loss', loss_weight=5.0),
                 loss_iou: dict = dict(type='mmdet.GIoULoss', loss_weight=2.0),
                 loss_dim: dict = dict(type='mmdet.L1Loss', loss_weight=1.0),
                 loss_angle: dict = dict(type='MultiBinAngleLoss', num_bins=12,
                                         loss_weight=1.0),
                 loss_depth: dict = dict(type='LaplacianDepthLoss', loss_weight=1.0),
                 loss_kpt: dict = dict(type='mmdet.L1Loss', loss_weight=2.0),
                 train_cfg: Optional[dict] = None,
                 test_cfg: Optional[dict] = None,
                 init_cfg=None) -> None:
        super().__init__(init_cfg=init_cfg)
        self.num_classes = num_classes
        self.embed_dims = embed_dims
        self.num_pred_layer = num_pred_layer
        self.with_box_refine = with_box_refine
        self.num_angle_bins = num_angle_bins
        self.depth_bias_init = depth_bias_init
        if depth_from_ground not in (None, 'pred', 'denorm'):
            raise ValueError(f"depth_from_ground must be None, 'pred' or 'denorm', got "
                             f'{depth_from_ground!r}')
        self.depth_from_ground = depth_from_ground
        self.ground_stride = ground_stride
        self.refine_proposals = bool(refine_proposals)
        self.with_keypoints = bool(with_keypoints)
        self.depth_from_corners = bool(depth_from_corners)
        if self.depth_from_corners and not (self.with_keypoints and
                                            depth_from_ground is not None):
            raise ValueError('depth_from_corners needs with_keypoints=True and a '
                             'depth_from_ground')
        if center_depth_weighting is not None:
            center_depth_weighting = tuple(float(e) for e in center_depth_weighting)
            if len(center_depth_weighting) != 2 or not all(
                    math.isfinite(e) for e in center_depth_weighting):
                raise ValueError('center_depth_weighting must be two finite exponents '
                                 f'(p_u, p_v), got {center_depth_weighting!r}')
        self.center_depth_weighting = center_depth_weighting
        self.center_depth_grad = float(center_depth_grad)
        if not (math.isfinite(self.center_depth_grad) and self.center_depth_grad >= 0):
            raise ValueError(f'center_depth_grad must be finite and >= 0, got '
                             f'{center_depth_grad!r}')
        self.iou_center_grad = float(iou_center_grad)
        if not (math.isfinite(self.iou_center_grad) and self.iou_center_grad >= 0):
            raise ValueError(f'iou_center_grad must be finite and >= 0, got '
                             f'{iou_center_grad!r}')
        self.with_quality = bool(with_quality)
        self.train_cfg = dict(train_cfg or {})
        self.test_cfg = dict(test_cfg or {})
        depth_output = self.test_cfg.get('depth_output', 'fused')
        if depth_output not in DEPTH_OUTPUTS:
            raise ValueError(f'test_cfg.depth_output must be one of {DEPTH_OUTPUTS}, '
                             f'got {depth_output!r}')
        if depth_output in ('ground', 'corners') and depth_from_ground is None:
            raise ValueError(f"test_cfg.depth_output={depth_output!r} needs a ground-plane "
                             'depth candidate (depth_from_ground)')
        if depth_output == 'corners' and not with_keypoints:
            raise ValueError("test_cfg.depth_output='corners' needs with_keypoints=True")
        self.train_cfg.setdefault('assigner', _default_assigner())
        self.assigner = TASK_UTILS.build(self.train_cfg['assigner'])

        if mean_size is None:
            if class_names is not None:
                mean_size = [_DEFAULT_MEAN_SIZE.get(n, (1.0, 1.0, 1.0)) for n in class_names]
            else:
                mean_size = [(1.0, 1.0, 1.0)] * num_classes
        mean_size = torch.as_tensor(mean_size, dtype=torch.float32)
        if mean_size.shape != (num_classes, 3) or not torch.isfinite(mean_size).all():
            raise ValueError(f'mean_size must be ({num_classes}, 3) finite (l, h, w), got '
                             f'{tuple(mean_size.shape)}')
        self.register_buffer('mean_size', mean_size, persistent=False)

        self.loss_cls = MODELS.build(loss_cls)
        self.loss_bbox = MODELS.build(loss_bbox)
        self.loss_center = MODELS.build(loss_center)
        self.loss_iou = MODELS.build(loss_iou)
        self.loss_dim = MODELS.build(loss_dim)
        if loss_angle.get('num_bins', num_angle_bins) != num_angle_bins:
            raise ValueError('loss_angle.num_bins must equal num_angle_bins')
        self.loss_angle = MODELS.build(loss_angle)
        self.loss_depth = MODELS.build(loss_depth)
        self.loss_kpt = MODELS.build(loss_kpt) if self.with_keypoints else None
        self.loss_quality = MODELS.build(loss_quality) if self.with_quality else None
        self.num_skipped_gt = 0
        self._init_layers()

    @property
    def num_depth_outputs(self) -> int:
        """Channels of the depth branch: depth logit and its log-sigma, plus one
        log-sigma per further candidate (ground plane; bottom corners)."""
        return 2 + (self.depth_from_ground is not None) + self.depth_from_corners

    def _init_layers(self) -> None:
        c, n = self.embed_dims, self.num_pred_layer
        self.cls_branches = nn.ModuleList([nn.Linear(c, self.num_classes) for _ in range(n)])
        self.reg_branches = nn.ModuleList([MLP(c, c, 6, 3) for _ in range(n)])
        # direct depth, its log-sigma (+ the log-sigmas of the ground-plane depth and
        # of the bottom corners' ground-plane depth)
        n_depth = self.num_depth_outputs
        self.depth_branches = nn.ModuleList([MLP(c, c, n_depth, 2) for _ in range(n)])
        self.dim_branches = nn.ModuleList([MLP(c, c, 3, 2) for _ in range(n)])
        self.angle_branches = nn.ModuleList(
            [MLP(c, c, 2 * self.num_angle_bins, 2) for _ in range(n)])
        if self.with_keypoints:
            self.kpt_branches = nn.ModuleList([MLP(c, c, 16, 2) for _ in range(n)])
        if self.with_quality:  # the 3D IoU of the query's box with its object (logit)
            self.quality_branches = nn.ModuleList([MLP(c, c, 1, 2) for _ in range(n)])
        self._reset_output_layers()

    def _reset_output_layers(self) -> None:
        bias_cls = bias_init_with_prob(0.01)
        depth_bias = float(depth_to_logit(torch.tensor(float(self.depth_bias_init))))
        for i in range(self.num_pred_layer):
            # residuals on the proposals start at zero (refine_proposals)
            nn.init.constant_(self.cls_branches[i].bias,
                              0.0 if self.refine_proposals else bias_cls)
            last = self.reg_branches[i].layers[-1]
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
            if not self.refine_proposals:
                nn.init.constant_(last.bias[2:], -2.0)
            last = self.depth_branches[i].layers[-1]
            nn.init.normal_(last.weight, std=1e-3)
            nn.init.constant_(last.bias, 0.0)
            if not self.refine_proposals:
                nn.init.constant_(last.bias[:1], depth_bias)
            last = self.dim_branches[i].layers[-1]
            nn.init.normal_(last.weight, std=1e-3)
            nn.init.zeros_(last.bias)
            if self.with_keypoints:
                last = self.kpt_branches[i].layers[-1]
                nn.init.normal_(last.weight, std=1e-3)
                nn.init.zeros_(last.bias)
            if self.with_quality:
                last = self.quality_branches[i].layers[-1]
                nn.init.normal_(last.weight, std=1e-3)
                nn.init.zeros_(last.bias)
            if self.refine_proposals:
                nn.init.normal_(self.cls_branches[i].weight, std=1e-3)
                last = self.angle_branches[i].layers[-1]
                nn.init.normal_(last.weight, std=1e-3)
                nn.init.zeros_(last.bias)

    def init_weights(self) -> None:
        super().init_weights()
        self._reset_output_layers()

    # ------------------------------------------------------------------ forward
    def forward_layer(self, idx: int, hidden: Tensor, reference: Tensor,
                      proposals: Optional[Dict[str, Tensor]] = None) -> Dict[str, Tensor]:
        """Predictions of decoder layer ``idx``: hidden (B, Q, C), reference (B, Q, 2);
        ``proposals`` (``refine_proposals``): the selected cells' raw dense outputs
        (B, Q, ...), see :meth:`DenseProposalHead.select_queries`."""
        cls = self.cls_branches[idx](hidden)
        reg = self.reg_branches[idx](hidden)
        depth_out = self.depth_branches[idx](hidden)
        dim_res = self.dim_branches[idx](hidden)
        angle = self.angle_branches[idx](hidden)
        kpt = self.kpt_branches[idx](hidden) if self.with_keypoints else None
        if proposals is not None:  # residuals on the raw dense outputs
            base = proposals
            if kpt is not None:
                kpt = kpt + base['kpt']
            cls = cls + base['cls']
            reg = torch.cat([reg[..., :2], reg[..., 2:6] + base['lrtb_logit']], -1)
            n = depth_out.shape[-1]
            lv_ground = base['ground_log_var'] if n > 2 else base['depth_log_var']
            bases = [base['depth_logit'], base['depth_log_var'], lv_ground]
            if n > 3:
                bases.append(base['corners_log_var'])
            depth_out = depth_out + torch.stack(bases[:n], -1)
            dim_res = dim_res + base['dim_res']
            angle = angle + torch.cat([base['angle_cls'], base['angle_res']], -1)
        out = dict(
            cls=cls,
            center=(reg[..., :2] + inverse_sigmoid(reference)).sigmoid(),
            lrtb=reg[..., 2:6].sigmoid(),
            depth_logit=depth_out[..., 0],
            depth_log_var=depth_out[..., 1],
            ground_log_var=depth_out[..., 2] if depth_out.shape[-1] > 2
            else depth_out[..., 1],
            dim_res=dim_res,
            angle_cls=angle[..., :self.num_angle_bins],
            angle_res=angle[..., self.num_angle_bins:])
        if depth_out.shape[-1] > 3:
            out['corners_log_var'] = depth_out[..., 3]
        if kpt is not None:
            out['kpt'] = kpt
        if self.with_quality:
            out['quality'] = self.quality_branches[idx](hidden)[..., 0]
        return out

    def ground_depth(self, center: Tensor, height: Tensor, batch_img_metas: List[dict],
                     ground_map: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        """Ground-plane depth of queries (camera frame, metres).

        Args:
            center: (L, B, Q, 2) projected gravity centres normalised by the input size.
            height: (L, B, Q) 3D heights (m).
            batch_img_metas: per image ``img_shape``, ``cam2img`` and (for ``'denorm'``
                or without a plane map) ``denorm`` of the network input.
            ground_map: (B, 4, Hg, Wg) predicted plane map at ``ground_stride``.
        Returns:
            depth (L, B, Q) and valid (L, B, Q): the ray meets the plane of gravity
            centres in front of the camera, between 0.5 and 300 m.
        """
        from monogae.ground import backproject_to_plane
        L, B, Q, _ = center.shape
        wh = center.new_tensor([[float(m['img_shape'][1]), float(m['img_shape'][0])]
                                for m in batch_img_metas])  # (B, 2)
        uv = center * wh[None, :, None, :]
        cams = torch.stack([as_cam2img_tensor(m['cam2img'], center, name='cam2img')
                            for m in batch_img_metas])  # (B, 4, 4)
        use_map = self.depth_from_ground == 'pred' and ground_map is not None and \
            ground_map.shape[1] == 4
        if use_map:
            hg, wg = ground_map.shape[-2:]
            grid = uv / (uv.new_tensor([wg, hg]) * self.ground_stride) * 2 - 1
            grid = grid.permute(1, 0, 2, 3)  # (B, L, Q, 2)
            plane = torch.nn.functional.grid_sample(
                ground_map, grid, mode='bilinear', padding_mode='border',
                align_corners=False)  # (B, 4, L, Q)
            plane = plane.permute(2, 0, 3, 1)  # (L, B, Q, 4)
        else:
            planes = []
            for m in batch_img_metas:
                if m.get('denorm', None) is None:
                    raise KeyError(f"sample {m.get('sample_idx', '?')}: depth_from_ground "
                                   "needs the frame's ground plane 'denorm' in metainfo")
                planes.append(torch.as_tensor(m['denorm'], dtype=center.dtype,
                                              device=center.device).reshape(4))
            plane = torch.stack(planes)[None, :, None, :].expand(L, B, Q, 4)
        norm = plane[..., :3].norm(dim=-1, keepdim=True).clamp(min=1e-6)
        plane = plane / norm
        # the gravity centre is half the height above the bottom centre along the camera's
        # -y (mmdet3d's camera boxes, the targets' convention), so n.g + d = -n_y h / 2
        # (= h / 2 only for a level camera; n_y < 0 for a normal pointing up)
        lift = 0.5 * height[..., None] * (-plane[..., 1:2])
        plane = torch.cat([plane[..., :3], plane[..., 3:] - lift], -1)
        _, depth, valid = backproject_to_plane(uv, cams[None, :, None], plane,
                                               min_depth=0.5, max_depth=300.0,
                                               fill_value=0.0)
        return depth, valid

    def corner_ground_depth(self, center: Tensor, kpt: Tensor, batch_img_metas: List[dict],
                            ground_map: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        """Ground-plane depth of queries from their 4 predicted bottom corners.

        Each bottom corner's ray (the keypoints 2, 3, 6, 7 of mmdet3d's corner order, at
        ``y = 0`` of the bottom-centre box) meets the ground plane at that pixel (no lift:
        the corners lie on the ground); the mean of the 4 points is the bottom centre,
        whose z is the gravity centre's (camera boxes are upright in the camera's y).

        Args:
            center: (L, B, Q, 2) projected gravity centres normalised by the input size.
            kpt: (L, B, Q, 16) corner offsets from the centre normalised by (W, H).
            batch_img_metas, ground_map: as :meth:`ground_depth`.
        Returns:
            depth (L, B, Q) and valid (L, B, Q): all 4 rays meet the plane (0.5-300 m).
        """
        L, B, Q, _ = center.shape
        uv = center[..., None, :] + kpt.reshape(L, B, Q, 8, 2)[..., [2, 3, 6, 7], :]
        depth, valid = self.ground_depth(uv.reshape(L, B, Q * 4, 2),
                                         uv.new_zeros(L, B, Q * 4), batch_img_metas,
                                         ground_map)
        depth, valid = depth.reshape(L, B, Q, 4), valid.reshape(L, B, Q, 4)
        return depth.mean(-1), valid.all(-1)

    def forward(self, hidden_states: Tensor, references: Tensor,
                last_only: bool = False, ground_map: Optional[Tensor] = None,
                batch_img_metas: Optional[List[dict]] = None,
                proposals: Optional[Dict[str, Tensor]] = None) -> Dict[str, Tensor]:
        """hidden_states (L, B, Q, C), references (L + 1, B, Q, 2), ``proposals`` (with
        ``refine_proposals``: dict of (B, Q, ...) raw dense outputs) ->
        dict of (L', B, Q, ...) tensors, L' = 1 if ``last_only`` else L:
        ``cls`` (.., K), ``center`` (.., 2), ``lrtb`` (.., 4), ``depth`` (metres),
        ``depth_log_var``, ``dim_res`` (.., 3), ``angle_cls``/``angle_res`` (.., bins)."""
        num_layers = hidden_states.shape[0]
        if num_layers != self.num_pred_layer:
            raise ValueError(f'MonoGAEHead: got {num_layers} decoder layers, built for '
                             f'{self.num_pred_layer}')
        if self.refine_proposals and proposals is None:
            raise ValueError('MonoGAEHead(refine_proposals=True) needs the proposals of '
                             "a DenseProposalHead (the detector's proposal_head)")
        layers = [num_layers - 1] if last_only else range(num_layers)
        outs = []
        for i in layers:
            ref = references[i] if self.with_box_refine else references[0]
            outs.append(self.forward_layer(i, hidden_states[i], ref,
                                           proposals if self.refine_proposals else None))
        res = {k: torch.stack([o[k] for o in outs]) for k in outs[0]}
        return self.finalize_depth(res, ground_map, batch_img_metas)

    def finalize_depth(self, res: Dict[str, Tensor], ground_map: Optional[Tensor] = None,
                       batch_img_metas: Optional[List[dict]] = None) -> Dict[str, Tensor]:
        """Raw branch outputs (L, B, Q, ...) with ``depth_logit`` / ``ground_log_var``
        -> ``depth`` in metres and, with ``depth_from_ground``, the depth candidates and
        their uncertainty-weighted ensemble (see :meth:`forward`).  Also used by
        :class:`DenseProposalHead`, whose cells play the role of queries.

        Runs in float32 also under autocast: the depth activation and the ray-plane
        intersection of the ground candidate lose metres in bf16 / fp16."""
        dev = res['cls'].device.type
        with torch.autocast(dev, enabled=False):
            res = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v
                   for k, v in res.items()}
            if ground_map is not None:
                ground_map = ground_map.float()
            return self._finalize_depth(res, ground_map, batch_img_metas)

    def _finalize_depth(self, res: Dict[str, Tensor], ground_map: Optional[Tensor],
                        batch_img_metas: Optional[List[dict]]) -> Dict[str, Tensor]:
        res['depth'] = 1.0 / (res.pop('depth_logit').sigmoid() + 1e-6) - 1.0
        ground_log_var = res.pop('ground_log_var')
        corners_log_var = res.pop('corners_log_var', None)
        if self.depth_from_ground is not None and batch_img_metas is not None:
            # 3D height from the most likely class's mean size (the class is not known
            # before matching; the class-mean heights of one dataset are close).  Centre,
            # height and plane map are detached: the depth losses must not pull the
            # projected centre, the size or the plane map away from their own targets
            # (measured: without it the centre and ground-map losses stall); the
            # centre gets center_depth_grad times their gradient (0: none).
            cls = res['cls'].detach().argmax(-1)
            height = (self.mean_size[cls][..., 1] +
                      res['dim_res'][..., 1].detach()).clamp(min=0.1)
            center = scale_grad(res['center'], self.center_depth_grad)
            g_depth, valid = self.ground_depth(
                center, height, batch_img_metas,
                ground_map.detach() if ground_map is not None else None)
            res['depth_direct'], res['log_var_direct'] = res['depth'], res['depth_log_var']
            res['depth_ground'], res['log_var_ground'] = g_depth, ground_log_var
            res['ground_valid'] = valid
            # the bottom corners' candidate, fused with depth_from_corners (otherwise
            # predict_by_feat reports it for the selected predictions only)
            if 'kpt' in res and corners_log_var is not None:
                res['depth_corners'], res['corners_valid'] = self.corner_ground_depth(
                    center, scale_grad(res['kpt'], self.center_depth_grad), batch_img_metas,
                    ground_map.detach() if ground_map is not None else None)
            # uncertainty-weighted ensemble (inverse variance of the Laplacian scales,
            # as MonoFlex combines its depth candidates).  The weights use the
            # candidates' log-variances detached: each log-variance is learned by its
            # own candidate's loss only.  (Measured: when the loss of the fused depth
            # also trains them, it inflates the direct candidate's variance to move
            # weight to the ground candidate, which slows the direct depth's own
            # learning -- a +0.3 m bias after 150 steps on the overfit frames.)
            cands = [res['depth'], g_depth]
            lvs = [res['depth_log_var'], ground_log_var.masked_fill(~valid, 1e4)]
            if corners_log_var is not None:
                res['log_var_corners'] = corners_log_var
                cands.append(res['depth_corners'].masked_fill(~res['corners_valid'], 0.0))
                lvs.append(corners_log_var.masked_fill(~res['corners_valid'], 1e4))
            lv = torch.stack(lvs, -1).detach()
            w = torch.softmax(-2.0 * lv, -1)
            res['depth'] = (w * torch.stack(cands, -1)).sum(-1)
            res['depth_log_var'] = -0.5 * torch.logsumexp(-2.0 * lv, -1)
        return res

    # ---------------------------------------------------------------- targets
    def _collect_gt(self, batch_data_samples: List) -> List[Dict[str, Tensor]]:
        """Per image: encoded targets (see ``coder.encode_targets``) + labels."""
        gts = []
        for ds in batch_data_samples:
            sid = ds.metainfo.get('sample_idx', '?')
            g3 = ds.gt_instances_3d
            g2 = ds.gt_instances
            boxes3d = g3.bboxes_3d.tensor if hasattr(g3.bboxes_3d, 'tensor') else \
                torch.as_tensor(g3.bboxes_3d)
            boxes3d = boxes3d[:, :7].float()
            labels = g3.labels_3d.long()
            n = len(labels)
            for name, holder in (('centers_2d', g3), ('bboxes', g2)):
                if name not in holder:
                    raise KeyError(f'sample {sid}: ground truth has no {name} (pack '
                                   "'centers_2d' and 'gt_bboxes' in the train pipeline)")
            # depth of the gravity centre; z of the box when the pipeline has no depths
            depths = g3.depths if 'depths' in g3 else boxes3d[:, 2]
            fields = dict(bboxes_3d=boxes3d, centers_2d=g3.centers_2d, depths=depths,
                          bboxes=g2.bboxes)
            for name, value in fields.items():
                if len(value) != n:
                    raise ValueError(f'sample {sid}: {name} has {len(value)} rows but '
                                     f'labels_3d has {n}')
            if n and (labels.min() < 0 or labels.max() >= self.num_classes):
                raise ValueError(f'sample {sid}: labels_3d outside [0, {self.num_classes})')
            c2d = torch.as_tensor(g3.centers_2d, dtype=torch.float32).reshape(-1, 2)
            dep = torch.as_tensor(depths, dtype=torch.float32).reshape(-1)
            b2d = torch.as_tensor(g2.bboxes, dtype=torch.float32).reshape(-1, 4)
            ok = torch.isfinite(boxes3d).all(1) & torch.isfinite(c2d).all(1) & \
                torch.isfinite(b2d).all(1) & torch.isfinite(dep) & (dep > 0)
            if not bool(ok.all()):
                bad = int((~ok).sum())
                self.num_skipped_gt += bad
                print_log(f'MonoGAEHead: sample {sid}: skipped {bad} ground-truth objects '
                          f'with non-finite values or depth <= 0 (total skipped: '
                          f'{self.num_skipped_gt})', logger='current', level=30)
                boxes3d, c2d, dep, b2d, labels = boxes3d[ok], c2d[ok], dep[ok], b2d[ok], \
                    labels[ok]
            tgt = encode_targets(boxes3d, b2d, c2d, ds.metainfo['img_shape'],
                                 self.num_angle_bins, depths=dep)
            if self.with_keypoints:
                if 'cam2img' not in ds.metainfo:
                    raise KeyError(f'sample {sid}: with_keypoints needs cam2img in metainfo')
                cam = as_cam2img_tensor(ds.metainfo['cam2img'], boxes3d, name='cam2img')
                tgt['kpt'], tgt['kpt_valid'] = keypoint_targets(
                    boxes3d, c2d, cam, ds.metainfo['img_shape'])
            tgt['labels'] = labels
            tgt['bboxes_3d'] = boxes3d  # bottom-centre boxes of the network input's camera
            gts.append(tgt)
        return gts

    def _assign(self, layer_out: Dict[str, Tensor], gts: List[Dict[str, Tensor]],
                metas: List[dict]) -> Tuple[Tensor, Tensor, Tensor]:
        """Hungarian matching per image -> (batch idx, query idx, gt idx), each (P,)."""
        b_idx, q_idx, g_idx = [], [], []
        for b, (gt, meta) in enumerate(zip(gts, metas)):
            if len(gt['labels']) == 0:
                continue
            h, w = meta['img_shape'][:2]
            wh = layer_out['center'].new_tensor([w, h])
            xyxy = center_lrtb_to_xyxy(layer_out['center'][b], layer_out['lrtb'][b], wh)
            pred = InstanceData(scores=layer_out['cls'][b], bboxes=xyxy,
                                centers_2d=layer_out['center'][b] * wh)
            gt_inst = InstanceData(labels=gt['labels'], bboxes=gt['bboxes_2d'],
                                   centers_2d=gt['center'] * wh)
            res = self.assigner.assign(pred, gt_inst, img_meta=dict(img_shape=(h, w)))
            pos = torch.nonzero(res.gt_inds > 0, as_tuple=False).squeeze(1)
            b_idx.append(torch.full_like(pos, b))
            q_idx.append(pos)
            g_idx.append(res.gt_inds[pos] - 1)
        dev = layer_out['cls'].device
        if not b_idx:
            e = torch.zeros(0, dtype=torch.long, device=dev)
            return e, e, e
        return torch.cat(b_idx), torch.cat(q_idx), torch.cat(g_idx)

    # ------------------------------------------------------------------- losses
    def loss_by_layer(self, layer_out: Dict[str, Tensor], gts: List[Dict[str, Tensor]],
                      metas: List[dict]) -> Dict[str, Tensor]:
        """Losses of one decoder layer; ``layer_out`` tensors are (B, Q, ...)."""
        b_idx, q_idx, g_idx = self._assign(layer_out, gts, metas)
        return self.loss_matched(layer_out, b_idx, q_idx, g_idx, gts, metas)

    def loss_matched(self, layer_out: Dict[str, Tensor], b_idx: Tensor, q_idx: Tensor,
                     g_idx: Tensor, gts: List[Dict[str, Tensor]], metas: List[dict],
                     with_cls: bool = True) -> Dict[str, Tensor]:
        """Losses of predictions ``layer_out`` (B, Q, ...) given the assignment
        ``(batch, query, gt)`` indices (each (P,), ``gt`` indexing image ``batch``'s
        ground truth).  ``with_cls=False`` leaves the classification loss to the caller
        (the dense head supervises its heatmap with a Gaussian focal loss)."""
        bsz, nq, k = layer_out['cls'].shape
        # gather the matched ground truth (concatenated over images)
        offsets = [0]
        for gt in gts:
            offsets.append(offsets[-1] + len(gt['labels']))
        keys = ('labels', 'center', 'lrtb', 'depth', 'dims', 'alpha_bin', 'alpha_res',
                'bboxes_2d')
        if 'kpt' in layer_out:
            keys += ('kpt', 'kpt_valid')
        if 'quality' in layer_out:
            keys += ('bboxes_3d',)
        cat = {key: torch.cat([gt[key] for gt in gts]).to(layer_out['cls'].device)
               for key in keys}
        offs = torch.as_tensor(offsets[:-1], dtype=torch.long, device=b_idx.device)
        flat_g = offs[b_idx] + g_idx if len(b_idx) else g_idx
        tgt = {key: v[flat_g] for key, v in cat.items()}

        labels = torch.full((bsz, nq), k, dtype=torch.long, device=b_idx.device)
        labels[b_idx, q_idx] = tgt['labels']
        num_pos = reduce_mean(layer_out['cls'].new_tensor(float(len(b_idx)))).clamp(min=1.0)
        num_pos = float(num_pos)

        losses = dict()
        if with_cls:
            losses['loss_cls'] = self.loss_cls(layer_out['cls'].reshape(-1, k),
                                               labels.reshape(-1), avg_factor=num_pos)
        sel = {key: v[b_idx, q_idx] for key, v in layer_out.items() if key != 'cls'}
        losses['loss_bbox'] = self.loss_bbox(sel['lrtb'], tgt['lrtb'], avg_factor=num_pos)
        center_weight = None
        if self.center_depth_weighting is not None:
            center_weight = center_weights_by_depth(tgt['depth'],
                                                    self.center_depth_weighting)
        losses['loss_center'] = self.loss_center(sel['center'], tgt['center'],
                                                 weight=center_weight, avg_factor=num_pos)
        wh = torch.stack([layer_out['cls'].new_tensor(
            [float(metas[b]['img_shape'][1]), float(metas[b]['img_shape'][0])])
            for b in range(bsz)])
        pred_xyxy = center_lrtb_to_xyxy(scale_grad(sel['center'], self.iou_center_grad),
                                        sel['lrtb'], wh[b_idx])
        losses['loss_iou'] = self.loss_iou(pred_xyxy, tgt['bboxes_2d'], avg_factor=num_pos)
        dims = self.mean_size[tgt['labels']] + sel['dim_res']
        losses['loss_dim'] = self.loss_dim(dims, tgt['dims'], avg_factor=num_pos)
        losses['loss_angle'] = self.loss_angle(sel['angle_cls'], sel['angle_res'],
                                               tgt['alpha_bin'], tgt['alpha_res'],
                                               avg_factor=num_pos)
        losses['loss_depth'] = self.loss_depth(sel['depth'], sel['depth_log_var'],
                                               tgt['depth'], avg_factor=num_pos)
        if 'kpt' in sel:
            weight = tgt['kpt_valid'].to(sel['kpt'].dtype).repeat_interleave(2, dim=-1)
            losses['loss_kpt'] = self.loss_kpt(sel['kpt'], tgt['kpt'], weight=weight,
                                               avg_factor=num_pos)
        if 'depth_ground' in sel:
            # each candidate is also supervised with its own uncertainty
            losses['loss_depth_direct'] = self.loss_depth(
                sel['depth_direct'], sel['log_var_direct'], tgt['depth'],
                avg_factor=num_pos)
            losses['loss_depth_ground'] = self.loss_depth(
                sel['depth_ground'], sel['log_var_ground'], tgt['depth'],
                weight=sel['ground_valid'].float(), avg_factor=num_pos)
        if 'log_var_corners' in sel:
            losses['loss_depth_corners'] = self.loss_depth(
                sel['depth_corners'], sel['log_var_corners'], tgt['depth'],
                weight=sel['corners_valid'].float(), avg_factor=num_pos)
        if 'quality' in sel:
            iou = self.matched_iou_3d(sel, tgt, b_idx, metas)
            losses['loss_quality'] = self.loss_quality(
                sel['quality'][:, None], iou[:, None].to(sel['quality'].dtype),
                avg_factor=num_pos)
        return losses

    def matched_iou_3d(self, sel: Dict[str, Tensor], tgt: Dict[str, Tensor],
                       b_idx: Tensor, metas: List[dict]) -> Tensor:
        """3D IoU (P,) of the matched predictions ``sel`` (decoded as at test time,
        with the matched object's class for the mean size; detached) with their
        objects' boxes ``tgt['bboxes_3d']``, in the camera frame of the network input:
        the target of the quality branch (``with_quality``)."""
        from monogae.evaluation.overlaps import aligned_iou_3d
        pred = tgt['bboxes_3d'].new_zeros(len(b_idx), 7)
        with torch.no_grad():
            dims = (self.mean_size[tgt['labels']] + sel['dim_res']).clamp(min=1e-2)
            bins = sel['angle_cls'].argmax(-1)
            alpha = bin_to_angle(bins, sel['angle_res'].gather(1, bins[:, None])[:, 0],
                                 self.num_angle_bins)
            for b in b_idx.unique().tolist():
                m = b_idx == b
                cam = as_cam2img_tensor(metas[b]['cam2img'], sel['center'], name='cam2img')
                pred[m] = decode_boxes(sel['center'][m].float(), sel['lrtb'][m].float(),
                                       sel['depth'][m].float(), dims[m].float(),
                                       alpha[m].float(), cam.float(),
                                       metas[b]['img_shape'])[0]
        return aligned_iou_3d(pred, tgt['bboxes_3d'])

    def loss(self, hidden_states: Tensor, references: Tensor,
             batch_data_samples: List, ground_map: Optional[Tensor] = None,
             gts: Optional[List[Dict[str, Tensor]]] = None,
             proposals: Optional[Dict[str, Tensor]] = None,
             dn: Optional[Dict] = None,
             o2m: Optional[Dict] = None) -> Dict[str, Tensor]:
        """Losses of the last layer (``loss_*``) and auxiliary layers (``d{i}.loss_*``).
        ``gts``: the batch's targets from :meth:`_collect_gt` when the caller has them
        already (the detector encodes them once for this head and its proposal head).
        ``dn``, ``o2m``: the detector's query denoising and one-to-many set (see
        :meth:`loss_by_feat`)."""
        outs = self(hidden_states, references, ground_map=ground_map,
                    batch_img_metas=[ds.metainfo for ds in batch_data_samples],
                    proposals=proposals)
        return self.loss_by_feat(outs, batch_data_samples, gts=gts, dn=dn, o2m=o2m)

    def loss_by_feat(self, outs: Dict[str, Tensor], batch_data_samples: List,
                     gts: Optional[List[Dict[str, Tensor]]] = None,
                     dn: Optional[Dict] = None,
                     o2m: Optional[Dict] = None) -> Dict[str, Tensor]:
        """Hungarian-matched losses per layer.  With ``dn`` (query denoising:
        ``num_matching``, the fixed assignment ``b_idx``, ``q_idx``, ``g_idx`` of the
        queries after the first ``num_matching``, ``loss_weight``) the matching runs on
        the first ``num_matching`` queries only and the denoising queries get the same
        losses on their own objects (``dn.loss_*``, ``d{i}.dn.loss_*``) times
        ``loss_weight``.  With ``o2m`` (hybrid matching: ``num_matching``,
        ``repeat``, ``loss_weight``) the queries after the first ``num_matching`` are
        matched by the same assigner to the ground truth repeated ``repeat`` times
        (``o2m.loss_*``, ``d{i}.o2m.loss_*``, times ``loss_weight``)."""
        if gts is None:
            gts = self._collect_gt(batch_data_samples)
        metas = [ds.metainfo for ds in batch_data_samples]
        num_layers = outs['cls'].shape[0]
        if dn is not None and o2m is not None:
            raise ValueError('MonoGAEHead.loss_by_feat: dn and o2m cannot be combined')
        nm = dn['num_matching'] if dn is not None else None
        gts_rep = repeat_targets(gts, o2m['repeat']) if o2m is not None else None
        losses = dict()
        for i in range(num_layers):
            layer = {k: v[i] for k, v in outs.items()}
            prefix = '' if i == num_layers - 1 else f'd{i}.'
            if dn is not None:
                dn_layer = {k: v[:, nm:] for k, v in layer.items()}
                layer = {k: v[:, :nm] for k, v in layer.items()}
                dn_losses = self.loss_matched(dn_layer, dn['b_idx'], dn['q_idx'],
                                              dn['g_idx'], gts, metas)
                losses.update({f'{prefix}dn.{k}': v * dn['loss_weight']
                               for k, v in dn_losses.items()})
            if o2m is not None:
                n1 = o2m['num_matching']
                many = {k: v[:, n1:] for k, v in layer.items()}
                layer = {k: v[:, :n1] for k, v in layer.items()}
                many_losses = self.loss_by_layer(many, gts_rep, metas)
                losses.update({f'{prefix}o2m.{k}': v * o2m['loss_weight']
                               for k, v in many_losses.items()})
            layer_losses = self.loss_by_layer(layer, gts, metas)
            losses.update({prefix + k: v for k, v in layer_losses.items()})
        return losses

    # ------------------------------------------------------------------ predict
    def predict(self, hidden_states: Tensor, references: Tensor, batch_data_samples: List,
                rescale: bool = True, ground_map: Optional[Tensor] = None,
                proposals: Optional[Dict[str, Tensor]] = None
                ) -> Tuple[List[InstanceData], List[InstanceData]]:
        metas = [ds.metainfo for ds in batch_data_samples]
        outs = self(hidden_states, references, last_only=True, ground_map=ground_map,
                    batch_img_metas=metas, proposals=proposals)
        return self.predict_by_feat({k: v[-1] for k, v in outs.items()}, metas,
                                    rescale=rescale, ground_map=ground_map)

    def _depth_candidates(self, outs: Dict[str, Tensor], b: int, q: Tensor, meta: dict,
                          ground_map: Optional[Tensor]) -> Dict[str, Tensor]:
        """``{'depth_direct', 'depth_ground', 'depth_corners': (n,)}`` of the queries
        ``q`` of image ``b`` (those the model has; NaN where invalid).  The bottom
        corners' candidate of a keypoint model that does not fuse it is computed here
        from ``ground_map`` (1, 4, Hg, Wg) of the image (or its ``denorm``)."""
        cands = {}
        for name, valid in (('depth_direct', None), ('depth_ground', 'ground_valid'),
                            ('depth_corners', 'corners_valid')):
            if name in outs:
                v = outs[name][b, q]
                if valid in outs:
                    v = v.masked_fill(~outs[valid][b, q], float('nan'))
                cands[name] = v
        if 'kpt' in outs and 'depth_corners' not in outs and \
                self.depth_from_ground is not None:
            gmap = ground_map[b:b + 1] if ground_map is not None else None
            z, ok = self.corner_ground_depth(
                outs['center'][b, q][None, None], outs['kpt'][b, q][None, None],
                [meta], gmap)
            cands['depth_corners'] = z[0, 0].masked_fill(~ok[0, 0], float('nan'))
        return cands

    def predict_by_feat(self, outs: Dict[str, Tensor], batch_img_metas: List[dict],
                        rescale: bool = True, ground_map: Optional[Tensor] = None
                        ) -> Tuple[List[InstanceData], List[InstanceData]]:
        """Decode the last layer's predictions (tensors (B, Q, ...)).

        Returns per image ``InstanceData(bboxes_3d, scores_3d, labels_3d)`` (original
        camera when ``rescale``, else the network input's possibly flipped camera) and
        ``InstanceData(bboxes, scores, labels)`` (original image pixels when ``rescale``).
        The 3D instances also hold the depth candidates (``depth_direct``,
        ``depth_ground``, ``depth_corners``; NaN where a ray misses the plane): the
        bottom corners' candidate of a keypoint model is computed here, for the kept
        predictions only, from ``ground_map`` (B, 4, Hg, Wg) (or ``denorm``).
        """
        max_per_img = int(self.test_cfg.get('max_per_img', 50))
        score_thr = float(self.test_cfg.get('score_thr', 0.0))
        depth_output = self.test_cfg.get('depth_output', 'fused')
        res3d, res2d = [], []
        bsz, nq, k = outs['cls'].shape
        for b in range(bsz):
            meta = batch_img_metas[b]
            scores = outs['cls'][b].sigmoid().reshape(-1)
            topk = min(max_per_img, scores.numel())
            scores, idx = scores.topk(topk)
            keep = scores > score_thr
            scores, idx = scores[keep], idx[keep]
            q = torch.div(idx, k, rounding_mode='floor')
            labels = idx % k
            cls_scores = scores
            depth_score = self.test_cfg.get('depth_score', False)
            if depth_score:
                scale = 1.0 if depth_score is True else float(depth_score)
                sigma = outs['depth_log_var'][b, q].clamp(max=10.0).exp()
                scores = scores * torch.exp(-scale * sigma)
            if 'quality' in outs and self.test_cfg.get('quality_score', True):
                scores = scores * outs['quality'][b, q].sigmoid()
            center, lrtb = outs['center'][b, q], outs['lrtb'][b, q]
            depth = outs['depth'][b, q]
            # the candidates of the top-k queries only when one of them places the
            # boxes; otherwise of the predictions NMS keeps (below)
            candidates = None
            if depth_output != 'fused':
                candidates = self._depth_candidates(outs, b, q, meta, ground_map)
                cand = candidates[f'depth_{depth_output}']
                depth = torch.where(torch.isfinite(cand) & (cand > 0), cand, depth)
            dims = self.mean_size[labels] + outs['dim_res'][b, q]
            dims = dims.clamp(min=1e-2)
            bins = outs['angle_cls'][b, q].argmax(-1)
            res = outs['angle_res'][b, q].gather(1, bins[:, None])[:, 0]
            alpha = bin_to_angle(bins, res, self.num_angle_bins)
            if 'cam2img' not in meta:
                raise KeyError(f"sample {meta.get('sample_idx', '?')}: metainfo has no cam2img")
            cam2img = as_cam2img_tensor(meta['cam2img'], center, name='cam2img')
            boxes3d, boxes2d = decode_boxes(center, lrtb, depth, dims, alpha, cam2img,
                                            meta['img_shape'])
            nms_thr = self.test_cfg.get('nms_iou_thr', None)
            if nms_thr is not None and len(scores):
                from mmcv.ops import batched_nms
                _, keep = batched_nms(boxes2d.float(), scores.float(), labels,
                                      dict(type='nms', iou_threshold=float(nms_thr)))
                keep = keep.sort().values
                boxes3d, boxes2d, scores, labels, q, cls_scores = (
                    boxes3d[keep], boxes2d[keep], scores[keep], labels[keep], q[keep],
                    cls_scores[keep])
                if candidates is not None:
                    candidates = {n: v[keep] for n, v in candidates.items()}
            if candidates is None:
                candidates = self._depth_candidates(outs, b, q, meta, ground_map)
            if rescale:
                bboxes_3d, boxes2d = boxes_to_original(
                    boxes3d, boxes2d, bool(meta.get('flip', False)),
                    meta.get('scale_factor', None), meta['img_shape'],
                    meta.get('ori_shape', None))
            else:
                bboxes_3d = CameraInstance3DBoxes(boxes3d, box_dim=7, origin=(0.5, 1.0, 0.5))
            r3 = InstanceData()
            r3.bboxes_3d = bboxes_3d
            r3.scores_3d = scores
            # the class probability alone: what drawing and inference thresholds apply
            # to (with depth_score, scores_3d also holds the depth confidence)
            r3.cls_scores = cls_scores
            r3.labels_3d = labels
            r3.depth_log_var = outs['depth_log_var'][b, q]
            # the depth candidates (z of the gravity centre, metres; a flip keeps z;
            # NaN where the candidate's ray misses the plane)
            for name, v in candidates.items():
                setattr(r3, name, v)
            r3.query_index = q  # which decoder query each prediction comes from
            r2 = InstanceData()
            r2.bboxes = boxes2d
            r2.scores = scores
            r2.labels = labels
            res3d.append(r3)
            res2d.append(r2)
        return res3d, res2d

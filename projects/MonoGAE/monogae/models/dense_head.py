"""Dense supervision of the visual encoder's tokens and query selection (two-stage).

A DETR decoder trained from scratch with one-to-one (Hungarian) matching gets one
positive per object and decoder layer per step, and its learnable queries start
anywhere: it needs many steps before it finds objects at all.  This head gives every
object a dense, CenterNet-style target on the encoder's stride-8 tokens and picks the
decoder's queries from them (Deformable DETR's two-stage variant, with DINO's top-k
query selection; the per-cell targets follow CenterNet / MonoDLE):

* per cell of encoder level ``level`` (default the 1/8 level): a class heatmap (K)
  and the same 3D parametrisation as :class:`MonoGAEHead` (projected gravity centre
  as an offset from the cell centre, 2D extents ``(l, r, t, b)``, depth with its
  uncertainty and the ground-plane candidate, size residual, heading bins);
* training: the heatmap is supervised with the Gaussian focal loss against Gaussians
  at the projected centres (radius from the 2D box, CenterNet); the regression
  targets sit on the cell holding each projected centre (clamped to the grid for
  centres outside the image) and on its neighbours within ``reg_radius`` cells,
  with :meth:`MonoGAEHead.loss_matched` (the decoder's own losses and weights);
* query selection: the ``num_queries`` highest local maxima of the heatmap (3x3
  max-pool) give the decoder's reference centres and extents (detached) and, through
  a projection of the tokens there, its content queries; the positional queries are
  an MLP of the sine encoding of the reference centre.

Frames: cells are on the padded network input (stride ``in_w / w`` x ``in_h / h``
pixels); centres and extents are normalised by the unpadded ``img_shape`` (W, H) as
in :mod:`monogae.models.coder`.
"""
import math
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from mmdet.models.layers.transformer import MLP, inverse_sigmoid
from mmdet.models.layers.transformer.utils import coordinate_to_encoding
from mmdet.models.utils.gaussian_target import gaussian2D, gaussian_radius
from mmdet.utils import reduce_mean
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule, bias_init_with_prob
from torch import Tensor, nn

from .coder import as_cam2img_tensor, depth_to_logit
from .denoising import noised_references

__all__ = ['DenseProposalHead', 'draw_gaussian_targets']


def _take(t: Tensor, idx: Tensor) -> Tensor:
    """Rows ``idx`` (B, Q) of per-cell values ``t`` (B, N) or (B, N, C)."""
    if t.dim() == 2:
        return t.gather(1, idx)
    return t.gather(1, idx[..., None].expand(-1, -1, t.shape[-1]))

# mmdet's Gaussian kernels (``gaussian2D``, sigma = diameter / 6) by radius, dtype and
# device: the same few radii recur every step
_KERNELS: Dict[tuple, Tensor] = {}


def _gaussian_kernel(radius: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    key = (radius, dtype, str(device))
    if key not in _KERNELS:
        _KERNELS[key] = gaussian2D(radius, sigma=(2 * radius + 1) / 6, dtype=dtype,
                                   device=device)
    return _KERNELS[key]


def draw_gaussian_targets(heat: Tensor, batch: Tensor, labels: Tensor, ix: Tensor,
                          iy: Tensor, radii: Sequence[int]) -> Tensor:
    """Draw CenterNet Gaussians into ``heat`` (B, K, H, W) in place, keeping the
    maximum where they overlap, and return it.

    Object j (all (M,) tensors on ``heat``'s device, ``radii`` host ints) gets mmdet's
    ``gaussian2D`` kernel of radius ``radii[j]`` centred on cell ``(ix[j], iy[j])`` of
    frame ``batch[j]``, class ``labels[j]``, clipped to the grid: the result of
    ``gen_gaussian_target`` called object by object, bitwise (the maximum is exact
    in any order), in one ``scatter_reduce``.
    """
    if not len(radii):
        return heat
    _, k, h, w = heat.shape
    big = max(radii)
    side = 2 * big + 1
    uniq = sorted(set(radii))
    table = heat.new_zeros((len(uniq), side, side))
    for i, r in enumerate(uniq):
        table[i, big - r:big + r + 1, big - r:big + r + 1] = _gaussian_kernel(
            r, heat.dtype, heat.device)
    slot = torch.as_tensor([uniq.index(r) for r in radii], device=heat.device)
    offs = torch.arange(-big, big + 1, device=heat.device)
    x = ix[:, None, None] + offs[None, None, :]  # (M, 1, side)
    y = iy[:, None, None] + offs[None, :, None]  # (M, side, 1)
    ok = ((x >= 0) & (x < w)) & ((y >= 0) & (y < h))  # (M, side, side)
    cell = ((batch * k + labels)[:, None, None] * h + y) * w + x
    heat.view(-1).scatter_reduce_(0, cell[ok], table[slot][ok], 'amax')
    return heat


# entries of the dense outputs that are not per-cell predictions
_NOT_PREDICTIONS = ('feat', 'grid', 'stride', 'raw', 'scene_log_depth')


@MODELS.register_module()
class DenseProposalHead(BaseModule):
    """Dense head on the encoder's tokens + top-k query selection (module docstring).

    Args:
        num_classes (int): object classes (set by the detector from its head).
        embed_dims (int): channels of the encoder memory (set by the detector).
        level (int): encoder level of the dense predictions (0 = stride 8).
        fuse_levels (Sequence[int], optional): encoder levels added to ``level``
            (nearest-resized, as the ground module fuses the neck levels): deeper
            context on the fine grid.  None: ``level`` alone.
        num_convs (int): 3x3 conv + ReLU layers before the 1x1 outputs.
        num_angle_bins (int): heading bins (as the decoder head).
        depth_bias_init (float): initial depth (metres).
        reg_radius (int): regression targets on the (2r+1)^2 cells around the centre
            cell (0: the centre cell only, as CenterNet).
        min_overlap (float): CenterNet's Gaussian radius parameter.
        loss_heatmap (dict): ``mmdet.GaussianFocalLoss``.
        reg_loss_weight (float): factor on the regression losses taken from the
            decoder head.
        reg_loss_weights (dict, optional): extra per-loss factors on top, e.g.
            ``dict(loss_center=4.0)`` (names as the decoder head's losses).
        nms_kernel (int): max-pool kernel of the local-maximum selection.
        scene_depth_weight (float): > 0 adds a dense auxiliary target, the scene depth
            of every cell (the ray through the cell centre meets the frame's ground
            plane ``denorm``; cells inside an object's 2D box take the depth of the
            nearest such object; cells above the horizon and outside boxes are
            ignored), predicted as a log-depth and trained with L1 on it times this
            weight (``enc.loss_scene_depth``).  Every cell, not just the ~3x3 cells
            of each object, then teaches the shared features the perspective of the
            camera (MonoDETR supervises an object-wise depth map the same way; the
            ground plane fills in the background).  0: off.
        num_keypoints (int): keypoint offsets per cell (16 with the decoder head's
            ``with_keypoints``: set by the detector), else 0.
        num_depth_outputs (int): depth channels per cell, 3 (depth logit, its
            log-sigma, the ground candidate's log-sigma) or 4 (plus the bottom
            corners' candidate: the decoder head's ``depth_from_corners``; set by the
            detector).
        fine_channels (int, optional): channels of a finer backbone feature (the
            detector's ``fine_feature_index``, e.g. the stride-4 stage): the conv
            tower's output is upsampled (bilinear) to its size and added to a 1x1
            projection of it (+ ReLU), and the dense predictions (and the selected queries' content) are made
            on that finer grid (CenterNet / MonoDLE predict at stride 4).  None: the
            level's own grid.
        head_channels (int, optional): a 3x3 conv with this many channels (+ ReLU)
            between the (fused) map and the 1x1 outputs, as CenterNet's and MonoDLE's
            heads (``head_conv``): spatial context on the prediction grid itself,
            where the fine path otherwise has only 1x1 layers.  The queries' content
            stays the map's tokens.  None: the 1x1 outputs on the map directly.
    """

    def __init__(self,
                 num_classes: int = 3,
                 embed_dims: int = 256,
                 level: int = 0,
                 fuse_levels: Optional[Sequence[int]] = None,
                 num_convs: int = 1,
                 num_angle_bins: int = 12,
                 depth_bias_init: float = 30.0,
                 reg_radius: int = 0,
                 min_overlap: float = 0.7,
                 loss_heatmap: dict = dict(type='mmdet.GaussianFocalLoss', loss_weight=1.0),
                 reg_loss_weight: float = 1.0,
                 reg_loss_weights: Optional[dict] = None,
                 nms_kernel: int = 3,
                 fine_channels: Optional[int] = None,
                 num_keypoints: int = 0,
                 num_depth_outputs: int = 3,
                 scene_depth_weight: float = 0.0,
                 head_channels: Optional[int] = None,
                 init_cfg=None) -> None:
        super().__init__(init_cfg=init_cfg)
        self.num_classes = num_classes
        self.embed_dims = embed_dims
        self.level = level
        self.fuse_levels = tuple(l for l in (fuse_levels or ()) if l != level)
        self.num_angle_bins = num_angle_bins
        self.depth_bias_init = depth_bias_init
        self.reg_radius = int(reg_radius)
        self.min_overlap = min_overlap
        self.reg_loss_weight = reg_loss_weight
        self.reg_loss_weights = dict(reg_loss_weights or {})
        if nms_kernel % 2 != 1:
            raise ValueError(f'nms_kernel must be odd, got {nms_kernel}')
        self.nms_kernel = nms_kernel
        c = embed_dims
        self.fine_channels = fine_channels
        if fine_channels is not None:
            self.fine_proj = nn.Sequential(nn.Conv2d(int(fine_channels), c, 1),
                                           nn.GroupNorm(min(32, c), c))
        tower = []
        for _ in range(num_convs):
            tower += [nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True)]
        self.tower = nn.Sequential(*tower)
        # outputs: class (K), centre offset (2), lrtb (4), depth (3|4), size (3), heading,
        # keypoints (num_keypoints, may be 0)
        self.num_keypoints = int(num_keypoints)
        self.scene_depth_weight = float(scene_depth_weight)
        self.num_depth_outputs = int(num_depth_outputs)
        if self.num_depth_outputs not in (3, 4):
            raise ValueError(f'num_depth_outputs must be 3 or 4, got {num_depth_outputs}')
        self.splits = (num_classes, 2, 4, self.num_depth_outputs, 3, 2 * num_angle_bins, self.num_keypoints,
                       1 if self.scene_depth_weight > 0 else 0)
        self.head_channels = head_channels
        if head_channels is not None:
            self.head_conv = nn.Sequential(nn.Conv2d(c, int(head_channels), 3, padding=1),
                                           nn.ReLU(inplace=True))
        self.out_conv = nn.Conv2d(c if head_channels is None else int(head_channels),
                                  sum(self.splits), 1)
        self.loss_heatmap = MODELS.build(loss_heatmap)
        # query selection: content from the selected tokens, position from the centre
        self.query_proj = nn.Sequential(nn.Linear(c, c), nn.LayerNorm(c))
        self.query_pos_head = MLP(c, c, c, 2)
        self._reset_output()

    def _reset_output(self) -> None:
        w, b = self.out_conv.weight, self.out_conv.bias
        nn.init.normal_(w, std=1e-3)
        nn.init.zeros_(b)
        k = self.num_classes
        with torch.no_grad():
            b[:k] = bias_init_with_prob(0.01)
            b[k + 2:k + 6] = -2.0  # lrtb: sigmoid(-2) of the image size
            b[k + 6] = float(depth_to_logit(torch.tensor(float(self.depth_bias_init))))

    def init_weights(self) -> None:
        super().init_weights()
        self._reset_output()

    # ------------------------------------------------------------------ forward
    def level_feature(self, memory: Tensor, spatial_shapes: Tensor,
                      level_start_index: Tensor) -> Tensor:
        """Tokens of ``level`` as a map (B, C, h, w) (plus the ``fuse_levels``)."""
        def as_map(lvl):
            h, w = (int(v) for v in spatial_shapes[lvl])
            start = int(level_start_index[lvl])
            tokens = memory[:, start:start + h * w]
            return tokens.transpose(1, 2).reshape(memory.shape[0], -1, h, w)
        fmap = as_map(self.level)
        for lvl in self.fuse_levels:
            fmap = fmap + F.interpolate(as_map(lvl), size=fmap.shape[-2:], mode='nearest')
        return fmap

    def forward(self, memory: Tensor, spatial_shapes: Tensor, level_start_index: Tensor,
                batch_img_metas: List[dict], bbox_head, ground_map: Optional[Tensor] = None,
                fine_feat: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """Dense predictions, each (B, N, ...) with N = h * w cells (row-major), in
        the format of :meth:`MonoGAEHead.forward` (``bbox_head`` finalises the depth:
        candidates and their ensemble), plus ``feat`` (B, N, C) the level's tokens and
        ``grid`` = (h, w), ``stride`` and ``raw`` (the branch outputs before the
        activations, (B, N, ...) each)."""
        fmap = self.level_feature(memory, spatial_shapes, level_start_index)
        if self.fine_channels is not None:
            if fine_feat is None:
                raise ValueError('DenseProposalHead(fine_channels=...) needs the fine '
                                 "feature (the detector's fine_feature_index)")
            # the queries' content comes from the fused fine map too
            fmap = F.relu(F.interpolate(self.tower(fmap), size=fine_feat.shape[-2:],
                                        mode='bilinear', align_corners=False) +
                          self.fine_proj(fine_feat))
            pred_in = fmap
        else:
            pred_in = self.tower(fmap)
        bsz, _, h, w = fmap.shape
        if self.head_channels is not None:
            pred_in = self.head_conv(pred_in)
        out = self.out_conv(pred_in).flatten(2).transpose(1, 2)  # (B, N, O)
        cls, off, lrtb, depth, dims, angle, kpt, scene = torch.split(out, self.splits,
                                                                     dim=-1)
        in_h, in_w = batch_img_metas[0].get('batch_input_shape',
                                            batch_img_metas[0]['img_shape'][:2])
        sx, sy = float(in_w) / w, float(in_h) / h
        ys, xs = torch.meshgrid(torch.arange(h, device=out.device, dtype=out.dtype),
                                torch.arange(w, device=out.device, dtype=out.dtype),
                                indexing='ij')
        cell = torch.stack([(xs.reshape(-1) + 0.5) * sx, (ys.reshape(-1) + 0.5) * sy], -1)
        wh = out.new_tensor([[float(m['img_shape'][1]), float(m['img_shape'][0])]
                             for m in batch_img_metas])  # (B, 2)
        center = (cell[None] + off * out.new_tensor([sx, sy])) / wh[:, None]
        # the raw outputs (the bases of MonoGAEHead.refine_proposals, see
        # select_queries; the extents' base is taken from the clamped reference there)
        raw = dict(cls=cls, depth_logit=depth[..., 0], depth_log_var=depth[..., 1],
                   ground_log_var=depth[..., 2], dim_res=dims,
                   angle_cls=angle[..., :self.num_angle_bins],
                   angle_res=angle[..., self.num_angle_bins:])
        if self.num_depth_outputs > 3:
            raw['corners_log_var'] = depth[..., 3]
        if self.num_keypoints:
            raw['kpt'] = kpt
        res = dict(raw, center=center, lrtb=lrtb.sigmoid())
        res = {k: v[None] for k, v in res.items()}
        res = {k: v[0] for k, v in bbox_head.finalize_depth(res, ground_map,
                                                            batch_img_metas).items()}
        res['feat'] = fmap.flatten(2).transpose(1, 2)
        if self.scene_depth_weight > 0:  # (B, N) log-depth, starting at depth_bias_init
            res['scene_log_depth'] = scene[..., 0] + math.log(self.depth_bias_init)
        res['raw'] = raw
        res['grid'] = (h, w)
        res['stride'] = (sx, sy)
        return res

    def local_maxima(self, cls: Tensor, grid: Tuple[int, int]) -> Tensor:
        """Class scores (B, N, K) with every non-local-maximum cell set to 0
        (per class, ``nms_kernel`` max-pool over the (h, w) grid)."""
        h, w = grid
        heat = cls.sigmoid().transpose(1, 2).reshape(cls.shape[0], -1, h, w)
        pad = (self.nms_kernel - 1) // 2
        hmax = F.max_pool2d(heat, self.nms_kernel, stride=1, padding=pad)
        heat = heat * (hmax == heat).to(heat.dtype)
        return heat.flatten(2).transpose(1, 2)

    def select_queries(self, dense: Dict[str, Tensor], num_queries: int
                       ) -> Dict[str, Tensor]:
        """Top ``num_queries`` local maxima -> ``query``, ``query_pos`` (B, Q, C),
        ``reference_points`` (B, Q, 2) and ``reference_lrtb`` (B, Q, 4) (detached),
        ``query_index`` (B, Q) cell indices and ``proposals``: the raw outputs of the
        selected cells (detached; ``lrtb_logit`` = ``inverse_sigmoid`` of the clamped
        ``reference_lrtb``, as the decoder refines it), the bases of
        ``MonoGAEHead(refine_proposals=True)``."""
        scores = self.local_maxima(dense['cls'].detach(), dense['grid']).max(-1).values
        k = min(num_queries, scores.shape[1])
        idx = scores.topk(k, dim=1).indices  # (B, Q)

        ref = _take(dense['center'].detach(), idx).clamp(1e-4, 1 - 1e-4)
        lrtb = _take(dense['lrtb'].detach(), idx).clamp(1e-4, 1 - 1e-4)
        return dict(self._queries_at(dense, idx, ref, lrtb), query_index=idx)

    def _queries_at(self, dense: Dict[str, Tensor], idx: Tensor, ref: Tensor,
                    lrtb: Tensor) -> Dict[str, Tensor]:
        """Decoder queries at the cells ``idx`` (B, Q) with reference centres ``ref``
        (B, Q, 2) and extents ``lrtb`` (B, Q, 4): content from the cells' tokens,
        position from the sine encoding of ``ref``, ``proposals`` the cells' raw dense
        outputs (detached) with ``lrtb_logit`` = ``inverse_sigmoid(lrtb)``."""
        query = self.query_proj(_take(dense['feat'], idx))
        pos = coordinate_to_encoding(ref, num_feats=self.embed_dims // 2)
        proposals = {k: _take(v.detach(), idx) for k, v in dense.get('raw', {}).items()}
        proposals['lrtb_logit'] = inverse_sigmoid(lrtb)
        return dict(query=query, query_pos=self.query_pos_head(pos),
                    reference_points=ref, reference_lrtb=lrtb, proposals=proposals)

    def denoising_queries(self, dense: Dict[str, Tensor], gts: List[Dict[str, Tensor]],
                          metas: List[dict], num_groups: int = 1, center_noise: float = 0.4,
                          extent_noise: float = 0.4,
                          generator: Optional[torch.Generator] = None
                          ) -> Optional[Dict[str, Tensor]]:
        """Denoising queries of the batch's ground truth (``monogae.models.denoising``),
        made like the selected proposals of :meth:`select_queries`.

        Args:
            dense: :meth:`forward`'s outputs.
            gts: encoded targets per image (``MonoGAEHead._collect_gt``).
            metas: the images' metainfo (``img_shape``).
        Returns:
            None when the batch has no object, else ``query``, ``query_pos`` (B, D, C),
            ``reference_points`` (B, D, 2), ``reference_lrtb`` (B, D, 4),
            ``proposals`` (dict of (B, D, ...)), ``group_size`` (int, D = num_groups *
            group_size) and the fixed assignment ``b_idx``, ``q_idx`` (index into the
            D denoising queries), ``g_idx`` (each (P,)).
        """
        counts = [len(g['labels']) for g in gts]
        size = max(counts) if counts else 0
        if size == 0:
            return None
        h, w = dense['grid']
        sx, sy = dense['stride']
        feat = dense['feat']
        device, dtype = feat.device, feat.dtype
        refs, lrtbs, cells, b_idx, q_idx, g_idx = [], [], [], [], [], []
        d = num_groups * size
        slot = torch.arange(d, device=device)
        for b, gt in enumerate(gts):
            n = counts[b]
            if n:
                gi = slot % size % n  # each group: the objects, repeated cyclically
                c, e = noised_references(gt['center'].to(device, dtype)[gi],
                                         gt['lrtb'].to(device, dtype)[gi], center_noise,
                                         extent_noise, generator=generator)
                b_idx.append(torch.full_like(slot, b))
                q_idx.append(slot)
                g_idx.append(gi)
            else:  # background queries at random cells
                c = torch.rand((d, 2), generator=generator, dtype=dtype).to(device)
                c = c.clamp(1e-4, 1 - 1e-4)
                e = torch.full((d, 4), 0.02, dtype=dtype, device=device)
            refs.append(c)
            lrtbs.append(e)
            # the cell under the noised centre (centres are normalised by the
            # unpadded img_shape, cells lie on the padded input)
            img_h, img_w = metas[b]['img_shape'][:2]
            ix = (c[:, 0] * float(img_w) / sx).floor().long().clamp(0, w - 1)
            iy = (c[:, 1] * float(img_h) / sy).floor().long().clamp(0, h - 1)
            cells.append(iy * w + ix)
        ref = torch.stack(refs)
        lrtb = torch.stack(lrtbs)
        idx = torch.stack(cells)  # (B, D)
        e = torch.zeros(0, dtype=torch.long, device=device)
        return dict(self._queries_at(dense, idx, ref, lrtb), group_size=size,
                    b_idx=torch.cat(b_idx) if b_idx else e,
                    q_idx=torch.cat(q_idx) if q_idx else e,
                    g_idx=torch.cat(g_idx) if g_idx else e)

    # ------------------------------------------------------------------ targets
    def targets(self, gts: List[Dict[str, Tensor]], dense: Dict[str, Tensor],
                metas: List[dict]) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """Gaussian heatmaps (B, N, K) and the regression assignment ``(batch, cell,
        gt)`` (each (P,)) from encoded targets (``MonoGAEHead._collect_gt``).

        All frames at once: the Gaussians' radii come from the 2D boxes in one host
        transfer, and :func:`draw_gaussian_targets` draws them in one scatter (the
        heatmaps of mmdet's per-object ``gen_gaussian_target``, bitwise)."""
        h, w = dense['grid']
        sx, sy = dense['stride']
        device = dense['cls'].device
        heat = dense['cls'].new_zeros((len(gts), self.num_classes, h, w))
        counts = [len(gt['labels']) for gt in gts]
        e = torch.zeros(0, dtype=torch.long, device=device)
        if not sum(counts):
            return heat.flatten(2).transpose(1, 2), e, e, e
        frames = [b for b, n in enumerate(counts) if n]
        center = torch.cat([gts[b]['center'] for b in frames])
        scale = center.new_tensor([[float(metas[b]['img_shape'][1]),
                                    float(metas[b]['img_shape'][0])]
                                   for b in frames for _ in range(counts[b])])
        uv = center * scale
        ix = (uv[:, 0] / sx).floor().long().clamp(0, w - 1)
        iy = (uv[:, 1] / sy).floor().long().clamp(0, h - 1)
        box = torch.cat([gts[b]['bboxes_2d'] for b in frames])
        bw = ((box[:, 2] - box[:, 0]) / sx).clamp(min=0)
        bh = ((box[:, 3] - box[:, 1]) / sy).clamp(min=0)
        radii = [max(0, int(gaussian_radius((bh_j, bw_j), self.min_overlap)))
                 for bh_j, bw_j in torch.stack([bh, bw], 1).tolist()]
        ix, iy = ix.to(device), iy.to(device)
        batch = torch.cat([torch.full((counts[b],), b, dtype=torch.long)
                           for b in frames]).to(device)
        labels = torch.cat([gts[b]['labels'] for b in frames]).long().to(device)
        draw_gaussian_targets(heat, batch, labels, ix, iy, radii)
        # regression cells: the centre's cell and its neighbours within reg_radius
        r = self.reg_radius
        offs = torch.arange(-r, r + 1, device=device)
        dy, dx = torch.meshgrid(offs, offs, indexing='ij')
        cx = ix[:, None] + dx.reshape(1, -1)
        cy = iy[:, None] + dy.reshape(1, -1)
        ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
        gidx = torch.cat([torch.arange(counts[b]) for b in frames]).to(device)
        heat = heat.flatten(2).transpose(1, 2)
        return (heat, batch[:, None].expand_as(cx)[ok], (cy * w + cx)[ok],
                gidx[:, None].expand_as(cx)[ok])

    def scene_depth_targets(self, gts: List[Dict[str, Tensor]], dense: Dict[str, Tensor],
                            metas: List[dict]) -> Tuple[Tensor, Tensor]:
        """Scene depth of every cell (see ``scene_depth_weight``): ``(depth (B, N),
        valid (B, N))``, metres (camera z), cells row-major on the dense grid.

        Ground: the ray through the cell centre (padded-input pixels) meets the
        frame's ``denorm`` plane between 0.5 and 300 m in front of the camera.  Objects:
        cells whose centre lies inside a ground-truth 2D box get the smallest depth of
        the boxes holding them (the nearest object is the visible one).  Cells outside
        the unpadded image are not valid."""
        from monogae.ground import backproject_to_plane
        h, w = dense['grid']
        sx, sy = dense['stride']
        ref = dense['cls']
        ys, xs = torch.meshgrid(torch.arange(h, device=ref.device, dtype=torch.float32),
                                torch.arange(w, device=ref.device, dtype=torch.float32),
                                indexing='ij')
        uv = torch.stack([(xs.reshape(-1) + 0.5) * sx, (ys.reshape(-1) + 0.5) * sy], -1)
        depths, valids = [], []
        for gt, meta in zip(gts, metas):
            if meta.get('denorm', None) is None:
                raise KeyError(f"sample {meta.get('sample_idx', '?')}: "
                               "scene_depth_weight needs the frame's ground plane "
                               "'denorm' in metainfo")
            cam = as_cam2img_tensor(meta['cam2img'], uv, name='cam2img')
            plane = torch.as_tensor(meta['denorm'], dtype=uv.dtype,
                                    device=uv.device).reshape(4)
            _, z, ok = backproject_to_plane(uv, cam, plane, min_depth=0.5,
                                            max_depth=300.0, fill_value=0.0)
            boxes = gt['bboxes_2d'].to(uv)
            if len(boxes):
                inside = ((uv[None, :, 0] >= boxes[:, None, 0]) &
                          (uv[None, :, 0] <= boxes[:, None, 2]) &
                          (uv[None, :, 1] >= boxes[:, None, 1]) &
                          (uv[None, :, 1] <= boxes[:, None, 3]))  # (M, N)
                obj = torch.where(inside, gt['depth'].to(uv)[:, None],
                                  torch.full_like(inside, float('inf'), dtype=uv.dtype))
                nearest = obj.min(0).values
                has_obj = torch.isfinite(nearest)
                z = torch.where(has_obj, nearest, z)
                ok = ok | has_obj
            img_h, img_w = meta['img_shape'][:2]
            ok = ok & (uv[:, 0] < float(img_w)) & (uv[:, 1] < float(img_h))
            depths.append(z)
            valids.append(ok)
        return torch.stack(depths), torch.stack(valids)

    def loss(self, dense: Dict[str, Tensor], gts: List[Dict[str, Tensor]],
             metas: List[dict], bbox_head) -> Dict[str, Tensor]:
        """``enc.loss_heatmap`` and ``enc.loss_*`` (the decoder head's regression
        losses on the assigned cells, times ``reg_loss_weight``)."""
        heat, b_idx, c_idx, g_idx = self.targets(gts, dense, metas)
        num_obj = sum(len(g['labels']) for g in gts)
        avg = float(reduce_mean(heat.new_tensor(float(num_obj))).clamp(min=1.0))
        pred = dense['cls'].sigmoid().clamp(1e-4, 1 - 1e-4)
        losses = dict(loss_heatmap=self.loss_heatmap(pred, heat, avg_factor=avg))
        outs = {k: v for k, v in dense.items() if k not in _NOT_PREDICTIONS}
        reg = bbox_head.loss_matched(outs, b_idx, c_idx, g_idx, gts, metas, with_cls=False)
        losses.update({k: v * self.reg_loss_weight * self.reg_loss_weights.get(k, 1.0)
                       for k, v in reg.items()})
        if self.scene_depth_weight > 0:
            z, ok = self.scene_depth_targets(gts, dense, metas)
            pred = dense['scene_log_depth']
            err = (pred - z.clamp(min=0.5).log()).abs() * ok.to(pred.dtype)
            n = float(reduce_mean(ok.sum().to(pred.dtype)).clamp(min=1.0))
            losses['loss_scene_depth'] = self.scene_depth_weight * err.sum() / n
        return {f'enc.{k}': v for k, v in losses.items()}

    def predictions(self, dense: Dict[str, Tensor]) -> Dict[str, Tensor]:
        """Dense outputs ready for :meth:`MonoGAEHead.predict_by_feat` (cells that are
        not local maxima get a score of 0)."""
        outs = {k: v for k, v in dense.items() if k not in _NOT_PREDICTIONS}
        scores = self.local_maxima(outs['cls'], dense['grid'])
        outs['cls'] = torch.logit(scores.clamp(1e-6, 1 - 1e-6))
        return outs

"""Ground feature module of MonoGAE: ground features, ground embeddings, ground map.

Pipeline (paper Sec. 3.2), all at stride 16 of the padded network input
(``Hg = H / 16``, ``Wg = W / 16``, the neck's 1/16 level):

1. fuse the neck levels at 1/8, 1/16, 1/32 by nearest resizing to 1/16 and addition;
2. ``num_convs`` x (3x3 conv + GroupNorm + ReLU) -> ground feature ``f_G`` (B, C, Hg, Wg);
3. ground encoder: ``num_layers`` x (multi-head self-attention + FFN) with a sine
   positional encoding -> ground embeddings (B, Hg*Wg, C);
4. ground predictor: 2 ResNet basic blocks + 1x1 conv on ``f_G`` -> ground map
   (B, 4, Hg, Wg) plane ``(a, b, c, d)`` per cell for the ``equation`` / ``refined``
   representations, (B, 1, Hg, Wg) ground depth (metres) for ``depth``; supervised by
   ``GroundPlaneMapLoss`` against ``data_sample.gt_ground_map`` / ``gt_ground_mask``.
   The raw 1x1-conv output is mapped per channel as ``raw * map_scale + map_offset`` so
   that a zero-initialised network starts at a plausible plane (0, -1, 0, d0).

Ablation switches: ``with_conv`` (step 2 off: f_G = fused features),
``with_ground_encoder`` (step 3 off: embeddings = f_G), ``with_ground_predictor``
(step 4 off: no ground map, no loss).
"""
import copy
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from mmcv.cnn import ConvModule
from mmdet.models.backbones.resnet import BasicBlock
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from .layers import CachedSinePositionalEncoding, GroundEncoder

__all__ = ['GroundFeatureModule', 'GROUND_REPR_CHANNELS']

GROUND_REPR_CHANNELS = {'equation': 4, 'refined': 4, 'depth': 1}
_DEFAULT_AFFINE = {
    # (scale, offset) per channel of the predicted map
    'equation': ((0.2, 0.2, 0.2, 2.0), (0.0, -1.0, 0.0, 5.0)),
    'refined': ((0.2, 0.2, 0.2, 2.0), (0.0, -1.0, 0.0, 5.0)),
    'depth': ((20.0, ), (40.0, )),
}


@MODELS.register_module()
class GroundFeatureModule(BaseModule):
    """Ground feature module (see the module docstring).

    Args:
        in_channels (int): channels of the neck levels (all equal).
        embed_dims (int): channels of f_G and of the ground embeddings.
        in_levels (Sequence[int]): indices of the neck levels to fuse (1/8, 1/16, 1/32).
        fuse_level (int): index (into the neck outputs) of the 1/16 level.
        ground_repr (str): 'refined' | 'equation' | 'depth'.
        num_convs (int): conv layers of step 2.
        with_conv / with_ground_encoder / with_ground_predictor (bool): ablation switches.
        encoder (dict): ``GroundEncoder`` kwargs (``num_layers``, ``layer_cfg``).
        positional_encoding (dict): ``SinePositionalEncoding`` kwargs.
        num_pred_blocks (int): ResNet basic blocks of the predictor.
        map_scale, map_offset (Sequence[float], optional): affine of the predicted map.
        norm_cfg (dict): norm of the convs and basic blocks.
        loss_ground (dict): loss config (``GroundPlaneMapLoss``).
    """

    def __init__(self,
                 in_channels: int = 256,
                 embed_dims: int = 256,
                 in_levels: Sequence[int] = (0, 1, 2),
                 fuse_level: int = 1,
                 ground_repr: str = 'refined',
                 num_convs: int = 2,
                 with_conv: bool = True,
                 with_ground_encoder: bool = True,
                 with_ground_predictor: bool = True,
                 encoder: dict = dict(
                     num_layers=1,
                     layer_cfg=dict(
                         self_attn_cfg=dict(embed_dims=256, num_heads=8, dropout=0.1),
                         ffn_cfg=dict(embed_dims=256, feedforward_channels=1024,
                                      ffn_drop=0.1))),
                 positional_encoding: dict = dict(num_feats=128, normalize=True),
                 num_pred_blocks: int = 2,
                 map_scale: Optional[Sequence[float]] = None,
                 map_offset: Optional[Sequence[float]] = None,
                 norm_cfg: dict = dict(type='GN', num_groups=32),
                 loss_ground: dict = dict(type='GroundPlaneMapLoss', loss_weight=1.0),
                 init_cfg=None) -> None:
        super().__init__(init_cfg=init_cfg)
        if ground_repr not in GROUND_REPR_CHANNELS:
            raise ValueError(f'ground_repr must be one of {sorted(GROUND_REPR_CHANNELS)}, '
                             f'got {ground_repr!r}')
        if fuse_level not in in_levels:
            raise ValueError(f'fuse_level {fuse_level} must be one of in_levels {in_levels}')
        self.in_levels = tuple(in_levels)
        self.fuse_level = fuse_level
        self.ground_repr = ground_repr
        self.out_channels = GROUND_REPR_CHANNELS[ground_repr]
        self.embed_dims = embed_dims
        self.with_conv = with_conv and num_convs > 0
        self.with_ground_encoder = with_ground_encoder
        self.with_ground_predictor = with_ground_predictor

        if self.with_conv:
            convs = []
            for i in range(num_convs):
                convs.append(ConvModule(in_channels if i == 0 else embed_dims, embed_dims, 3,
                                        padding=1, norm_cfg=norm_cfg,
                                        act_cfg=dict(type='ReLU')))
            self.convs = nn.Sequential(*convs)
        elif in_channels != embed_dims:
            # channel adapter only (no spatial context) when the conv stage is ablated
            self.convs = nn.Conv2d(in_channels, embed_dims, 1)
        else:
            self.convs = nn.Identity()

        self.positional_encoding = CachedSinePositionalEncoding(**positional_encoding)
        if 2 * self.positional_encoding.num_feats != embed_dims:
            raise ValueError(f'positional_encoding.num_feats * 2 must equal embed_dims '
                             f'({embed_dims}), got {self.positional_encoding.num_feats}')
        if with_ground_encoder:
            self.encoder = GroundEncoder(**copy.deepcopy(encoder))

        if with_ground_predictor:
            blocks = [BasicBlock(embed_dims, embed_dims, norm_cfg=norm_cfg)
                      for _ in range(num_pred_blocks)]
            self.predictor = nn.Sequential(*blocks)
            self.pred_out = nn.Conv2d(embed_dims, self.out_channels, 1)
            scale, offset = _DEFAULT_AFFINE[ground_repr]
            scale = scale if map_scale is None else map_scale
            offset = offset if map_offset is None else map_offset
            if len(scale) != self.out_channels or len(offset) != self.out_channels:
                raise ValueError(f'map_scale/map_offset need {self.out_channels} values for '
                                 f'ground_repr={ground_repr!r}')
            self.register_buffer('map_scale', torch.tensor(scale, dtype=torch.float32),
                                 persistent=False)
            self.register_buffer('map_offset', torch.tensor(offset, dtype=torch.float32),
                                 persistent=False)
            self.loss_ground = MODELS.build(loss_ground)
            self._reset_pred_out()

    def _reset_pred_out(self) -> None:
        # near-zero output: the map starts at map_offset (a plausible plane / depth)
        nn.init.normal_(self.pred_out.weight, std=1e-3)
        nn.init.zeros_(self.pred_out.bias)

    def init_weights(self) -> None:
        super().init_weights()
        if self.with_ground_predictor:
            self._reset_pred_out()

    def fuse(self, mlvl_feats: Sequence[Tensor]) -> Tensor:
        """Nearest-resize the ``in_levels`` to the ``fuse_level`` size and add them."""
        target = mlvl_feats[self.fuse_level]
        size = target.shape[-2:]
        out = target
        for lvl in self.in_levels:
            if lvl == self.fuse_level:
                continue
            feat = mlvl_feats[lvl]
            if feat.shape[-2:] != size:
                feat = F.interpolate(feat, size=size, mode='nearest')
            out = out + feat
        return out

    def forward(self, mlvl_feats: Sequence[Tensor],
                mask: Optional[Tensor] = None,
                prior: Union[Tensor, Sequence[Tensor], None] = None
                ) -> Dict[str, Optional[Tensor]]:
        """Args:
            mlvl_feats: neck outputs, each (B, C_in, H_l, W_l).
            mask: (B, Hg, Wg) bool padding mask of the fuse level (True = padding) or None.
            prior: (B, C) per-frame prior of the map (e.g. the calibrated plane
                ``denorm`` for the plane representations), or per cell (the camera
                ground map) a (B, C, h, w) tensor or B maps (C, h_i, w_i) (each at
                most the grid's size; a map smaller than the grid is padded once with
                its edge cells): the map is then
                ``prior + raw * map_scale`` (a residual on the prior) instead of
                ``map_offset + raw * map_scale``.

        Returns dict:
            ``ground_feat`` f_G (B, C, Hg, Wg); ``ground_embed`` (B, Hg*Wg, C);
            ``ground_pos`` (B, Hg*Wg, C); ``ground_mask`` (B, Hg*Wg) bool or None;
            ``ground_map`` (B, 4|1, Hg, Wg) or None (predictor off);
            ``prior_map`` (B, 4|1, Hg, Wg): the prior on the grid (what the residual
            is added to), or None without a prior or predictor.
        """
        fused = self.fuse(mlvl_feats)
        feat = self.convs(fused)
        b, c, h, w = feat.shape
        if mask is not None and mask.shape != (b, h, w):
            raise ValueError(f'GroundFeatureModule: mask shape {tuple(mask.shape)} does not '
                             f'match the ground feature ({b}, {h}, {w})')
        pos = self.positional_encoding(mask, input=feat) if mask is not None else \
            self.positional_encoding(None, input=feat)
        pos = pos.flatten(2).transpose(1, 2)
        embed = feat.flatten(2).transpose(1, 2)
        flat_mask = mask.flatten(1) if mask is not None else None
        if self.with_ground_encoder:
            embed = self.encoder(query=embed, query_pos=pos, key_padding_mask=flat_mask)
        ground_map = prior_map = None
        if self.with_ground_predictor:
            raw = self.pred_out(self.predictor(feat))
            if prior is not None and (not torch.is_tensor(prior) or prior.dim() == 4):
                offset = self._prior_maps(prior, b, h, w, raw)
            elif prior is not None:
                if prior.shape != (b, self.out_channels):
                    raise ValueError(f'GroundFeatureModule: prior must be ({b}, '
                                     f'{self.out_channels}), got {tuple(prior.shape)}')
                offset = prior.to(raw.dtype)[:, :, None, None]
            else:
                offset = self.map_offset.view(1, -1, 1, 1)
            ground_map = raw * self.map_scale.view(1, -1, 1, 1) + offset
            if prior is not None:
                prior_map = offset.expand(b, -1, h, w)
        return dict(ground_feat=feat, ground_embed=embed, ground_pos=pos,
                    ground_mask=flat_mask, ground_map=ground_map, prior_map=prior_map)

    def _prior_maps(self, prior: Union[Tensor, Sequence[Tensor]], b: int, h: int, w: int,
                    like: Tensor) -> Tensor:
        """Per-cell priors -> (B, C, h, w) on the grid: a frame's map smaller than the
        grid (an image padded to a larger batch) continues with its edge cells."""
        maps = list(prior)
        if len(maps) != b:
            raise ValueError(f'GroundFeatureModule: {len(maps)} prior maps for a batch of '
                             f'{b}')
        out = []
        for i, m in enumerate(maps):
            if m.dim() != 3 or m.shape[0] != self.out_channels or m.shape[1] > h or \
                    m.shape[2] > w:
                raise ValueError(f'GroundFeatureModule: prior map {i} must be '
                                 f'({self.out_channels}, <= {h}, <= {w}), got '
                                 f'{tuple(m.shape)}')
            m = m.to(device=like.device, dtype=like.dtype)
            if m.shape[1:] != (h, w):
                m = F.pad(m[None], (0, w - m.shape[2], 0, h - m.shape[1]),
                          mode='replicate')[0]
            out.append(m)
        return torch.stack(out)

    def get_targets(self, batch_data_samples: List, shape: Tuple[int, int],
                    device) -> Tuple[Tensor, Tensor]:
        """Stack ``gt_ground_map`` (B, C, Hg, Wg) and ``gt_ground_mask`` (B, Hg, Wg).

        A sample's map may be smaller than the batch grid ``shape`` (an image padded to
        a larger batch); it is padded at the right/bottom with invalid cells."""
        maps, masks = [], []
        for ds in batch_data_samples:
            sid = ds.metainfo.get('sample_idx', '?')
            if 'gt_ground_map' not in ds or 'gt_ground_mask' not in ds:
                raise KeyError(f'GroundFeatureModule: data sample {sid} has no '
                               'gt_ground_map/gt_ground_mask (add GenerateGroundPlaneMap '
                               'to the train pipeline and pack it)')
            gmap = torch.as_tensor(ds.gt_ground_map, dtype=torch.float32, device=device)
            gmask = torch.as_tensor(ds.gt_ground_mask, device=device).bool()
            hg, wg = int(shape[0]), int(shape[1])
            if gmap.dim() != 3 or gmap.shape[0] != self.out_channels or \
                    gmap.shape[1] > hg or gmap.shape[2] > wg:
                raise ValueError(f'GroundFeatureModule: sample {sid}: gt_ground_map has shape '
                                 f'{tuple(gmap.shape)}, expected ({self.out_channels}, {hg}, '
                                 f'{wg}) (ground_repr={self.ground_repr!r}, stride 16 of the '
                                 'padded input)')
            if tuple(gmask.shape) != tuple(gmap.shape[1:]):
                raise ValueError(f'GroundFeatureModule: sample {sid}: gt_ground_mask has shape '
                                 f'{tuple(gmask.shape)}, gt_ground_map {tuple(gmap.shape)}')
            if gmap.shape[1:] != (hg, wg):
                # image smaller than the batch (batch padding): pad, masked out
                ph, pw = hg - gmap.shape[1], wg - gmap.shape[2]
                gmap = F.pad(gmap, (0, pw, 0, ph))
                gmask = F.pad(gmask, (0, pw, 0, ph), value=False)
            maps.append(gmap)
            masks.append(gmask)
        return torch.stack(maps), torch.stack(masks)

    def loss(self, ground_map: Optional[Tensor], batch_data_samples: List) -> Dict[str, Tensor]:
        """``{'loss_ground': ...}`` (empty dict when the predictor is off)."""
        if not self.with_ground_predictor or ground_map is None:
            return {}
        target, mask = self.get_targets(batch_data_samples, ground_map.shape[-2:],
                                        ground_map.device)
        return dict(loss_ground=self.loss_ground(ground_map, target, mask))

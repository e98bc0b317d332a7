"""The MonoGAE detector (Yang et al., roadside monocular 3D detection with ground-aware
embeddings) in the style of mmdet 3.x's ``DetectionTransformer``.

Data flow (shapes for a 512x928 input, C = 256)::

    imgs (B, 3, H, W)
      -> backbone (ResNet, 1/8, 1/16, 1/32) -> neck (ChannelMapper, + 1/64): 4 levels
      -> pre_transformer: flatten levels, padding masks, sine + level embeddings
      -> forward_ground:  GroundFeatureModule -> ground embeddings (B, Hg*Wg, C),
                          ground map (B, 4|1, Hg, Wg)
      -> forward_encoder: VisualEncoder (deformable self-attention) -> memory
      -> pre_decoder:     learnable queries (Q) + reference points (sigmoid(fc(pos)))
      -> forward_decoder: GroundGuidedDecoder (ground cross-attn, self-attn,
                          deformable cross-attn, FFN; iterative refinement)
      -> bbox_head:       MonoGAEHead (losses / decoding)

``predict`` returns ``Det3DDataSample``s with ``pred_instances_3d`` (boxes in the
original image's camera), ``pred_instances`` (2D boxes in original pixels) and
``pred_ground_map`` (C, Hg, Wg) on the network input's grid (stride 16 of the padded,
possibly flipped input; ``metainfo['flip']`` tells).  The ground cross-attention
weights of the last forward are returned by :meth:`MonoGAE.get_ground_attn_weights`.
"""
import copy
import logging
from typing import Dict, List, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from mmengine.logging import print_log
from mmengine.model import xavier_init
from mmdet3d.models.detectors import Base3DDetector
from mmdet3d.registry import MODELS
from mmdet3d.structures import CameraInstance3DBoxes
from torch import Tensor, nn
from torch.nn.init import normal_

from .denoising import check_denoising_cfg, denoising_attn_mask
from .hybrid import check_one_to_many_cfg, hybrid_attn_mask
from .layers import CachedSinePositionalEncoding

__all__ = ['MonoGAE']


def _get_valid_ratio(mask: Tensor) -> Tensor:
    """(B, H, W) bool padding mask -> (B, 2) valid (w, h) ratios."""
    _, h, w = mask.shape
    valid_h = torch.sum(~mask[:, :, 0], 1)
    valid_w = torch.sum(~mask[:, 0, :], 1)
    return torch.stack([valid_w.float() / w, valid_h.float() / h], -1)


def _level_mask(masks: Tensor, h: int, w: int) -> Tensor:
    """(B, H, W) input padding mask (1 = padding) -> (B, h, w) bool mask of a level."""
    return F.interpolate(masks[None], size=(h, w))[0].bool()


def undo_camera_perturbation(res3d, res2d, meta):
    """Map predictions made on an ``ExtrinsicPerturbation``-ed image back to the camera
    of the annotations (in place).

    ``meta['cam_perturbation']`` maps points of the original camera to the perturbed
    one (``p' = R p + t``); boxes go back with the inverse (kept upright, see
    ``monogae.transforms.rotate_boxes_upright``), 2D boxes with the inverse pure-rotation
    homography ``K R^T K^-1`` (bounds of the warped corners).
    """
    import numpy as np

    from monogae.transforms import rotate_boxes_upright
    T = np.asarray(meta['cam_perturbation'], dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    boxes = res3d.bboxes_3d.tensor
    back = rotate_boxes_upright(boxes.detach().cpu().numpy(), R.T, -R.T @ t)
    res3d.bboxes_3d = CameraInstance3DBoxes(boxes.new_tensor(back), box_dim=7,
                                            origin=(0.5, 1.0, 0.5))
    K = np.asarray(meta.get('ori_cam2img', meta['cam2img']), dtype=np.float64)[:3, :3]
    H = K @ R.T @ np.linalg.inv(K)
    b = res2d.bboxes.detach().cpu().numpy().astype(np.float64)
    if len(b):
        corners = np.stack([b[:, [0, 1]], b[:, [2, 1]], b[:, [0, 3]], b[:, [2, 3]]], 1)
        hom = np.concatenate([corners, np.ones(corners.shape[:2] + (1,))], -1) @ H.T
        uv = hom[..., :2] / hom[..., 2:3]
        out = np.concatenate([uv.min(1), uv.max(1)], -1)
        res2d.bboxes = res2d.bboxes.new_tensor(out)


@MODELS.register_module()
class MonoGAE(Base3DDetector):
    """MonoGAE detector.

    Args:
        backbone, neck (dict): e.g. ``mmdet.ResNet`` (out_indices (1, 2, 3)) and
            ``mmdet.ChannelMapper`` (num_outs=4).
        ground_module (dict, optional): ``GroundFeatureModule``; None disables the
            ground branch (the decoder must then be built without ground attention).
        encoder (dict): ``VisualEncoder`` kwargs (``type`` optional).
        decoder (dict): ``GroundGuidedDecoder`` kwargs (``type`` optional).
        bbox_head (dict): ``MonoGAEHead``.
        positional_encoding (dict): ``SinePositionalEncoding`` kwargs of the visual
            tokens.
        num_queries (int): learnable object queries (paper: 100).
        num_feature_levels (int): neck levels used by the visual encoder (4).
        ground_level (int): index of the 1/16 level (the ground grid).
        with_box_refine (bool): iterative reference refinement.
        proposal_head (dict, optional): ``DenseProposalHead``: dense supervision of
            the encoder's tokens and top-k query selection (two-stage); None keeps
            the learnable queries of the paper.
        fine_feature_index (int, optional): index of a backbone output (e.g. 0, the
            stride-4 stage, with ``out_indices`` starting at 0) that bypasses the neck
            and goes to the proposal head (its ``fine_channels``: dense predictions
            on a finer grid).  The neck gets the other outputs.
        decoder_fine_level (bool): the decoder's deformable cross-attention also
            samples the proposal head's fine map (the stride-4 grid of
            ``fine_feature_index``, ``embed_dims`` channels), as one more level after
            the neck's: the layers that refine the projected centre see the finest
            features (the ground-plane depth follows the centre's v to a fraction of
            a stride-8 cell).  The decoder's ``cross_attn_cfg.num_levels`` must be
            ``num_feature_levels`` (it is raised by one here).  Needs a
            ``proposal_head`` with ``fine_channels``.
        denoising (dict, optional): query denoising in training (DN-DETR / DINO;
            :mod:`monogae.models.denoising`): ``num_groups``, ``center_noise``,
            ``extent_noise``, ``loss_weight``; needs a ``proposal_head`` and
            ``bbox_head.refine_proposals``.  None: off.  Test time is unchanged.
        one_to_many (dict, optional): hybrid matching in training (H-DETR;
            :mod:`monogae.models.hybrid`): a second set of ``num_queries`` selected
            queries, hidden from the one-to-one queries in self-attention, matched to
            the ground truth repeated ``repeat`` times (losses ``o2m.*`` times
            ``loss_weight``); needs a ``proposal_head`` and
            ``bbox_head.refine_proposals``, and excludes ``denoising``.  None: off.
            Test time is unchanged.
        cnn_autocast (str, optional): ``'bf16'`` runs backbone and neck under bf16
            autocast on CPU (training and inference; their outputs are cast back to
            float32, the transformer, heads and losses stay in float32); None: fp32.
        ground_prior (str, optional): ``'denorm'`` predicts the plane map as a
            residual on the frame's calibrated plane (``metainfo['denorm']``, also
            at test time: roadside cameras are calibrated); ``'camera_map'`` on the
            camera ground map of the input (``data_sample.ground_prior_map`` from
            ``GenerateCameraGroundPrior``: the calibrated plane refined by the ground
            points of the camera's training annotations, also at test time; see
            :mod:`monogae.ground.camera_prior`); None starts from the module's fixed
            offset.
        ground_depth_map (str): the plane map that the ground-plane depth candidates
            of the heads (``bbox_head.depth_from_ground='pred'`` and the proposal
            head) sample: ``'pred'`` (default) the ground module's predicted map,
            ``'prior'`` the prior itself (``ground_prior``: the camera ground map or
            the calibrated plane, also at test time), while the predicted map still
            trains the ground branch.  With ``ground_prior='camera_map'`` the
            candidate then uses the ground that the camera's training annotations
            measured (docs/learning.md: with the true centre and height, its median
            depth error at 30-60 m is 0.22 m against 0.76 m from the predicted map).
    """

    def __init__(self,
                 backbone: dict,
                 neck: dict,
                 encoder: dict,
                 decoder: dict,
                 bbox_head: dict,
                 ground_module: Optional[dict] = None,
                 positional_encoding: dict = dict(num_feats=128, normalize=True,
                                                  offset=-0.5),
                 num_queries: int = 100,
                 num_feature_levels: int = 4,
                 ground_level: int = 1,
                 with_box_refine: bool = True,
                 proposal_head: Optional[dict] = None,
                 fine_feature_index: Optional[int] = None,
                 ground_prior: Optional[str] = None,
                 denoising: Optional[dict] = None,
                 one_to_many: Optional[dict] = None,
                 decoder_fine_level: bool = False,
                 ground_depth_map: str = 'pred',
                 cnn_autocast: Optional[str] = None,
                 train_cfg: Optional[dict] = None,
                 test_cfg: Optional[dict] = None,
                 data_preprocessor: Optional[dict] = None,
                 init_cfg=None) -> None:
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        self.num_queries = num_queries
        self.num_feature_levels = num_feature_levels
        self.ground_level = ground_level
        self.with_box_refine = with_box_refine
        self.train_cfg = train_cfg
        self.test_cfg = test_cfg

        self.backbone = MODELS.build(backbone)
        self.neck = MODELS.build(neck)
        encoder = dict(copy.deepcopy(encoder))
        encoder.setdefault('type', 'VisualEncoder')
        decoder = dict(copy.deepcopy(decoder))
        decoder.setdefault('type', 'GroundGuidedDecoder')
        self.decoder_fine_level = bool(decoder_fine_level)
        if self.decoder_fine_level:
            layer_cfg = decoder.setdefault('layer_cfg', {})
            cross = dict(layer_cfg.get('cross_attn_cfg', {}))
            if cross.get('num_levels', 4) != num_feature_levels:
                raise ValueError('MonoGAE(decoder_fine_level=True): the decoder\'s '
                                 f"cross_attn_cfg.num_levels ({cross.get('num_levels', 4)}) "
                                 f'must equal num_feature_levels ({num_feature_levels}); '
                                 'the fine level is added to it')
            cross['num_levels'] = num_feature_levels + 1
            layer_cfg['cross_attn_cfg'] = cross
        self.encoder = MODELS.build(encoder)
        self.decoder = MODELS.build(decoder)
        self.ground_module = MODELS.build(ground_module) if ground_module is not None \
            else None
        if self.decoder.with_ground_attn and self.ground_module is None:
            raise ValueError('MonoGAE: the decoder has ground cross-attention but '
                             'ground_module is None')
        self.embed_dims = self.decoder.embed_dims
        if self.encoder.embed_dims != self.embed_dims:
            raise ValueError(f'encoder ({self.encoder.embed_dims}) and decoder '
                             f'({self.embed_dims}) embed_dims differ')

        bbox_head = dict(copy.deepcopy(bbox_head))
        bbox_head.update(num_pred_layer=self.decoder.num_layers, embed_dims=self.embed_dims,
                         with_box_refine=with_box_refine, train_cfg=train_cfg,
                         test_cfg=test_cfg)
        self.bbox_head = MODELS.build(bbox_head)

        self.positional_encoding = CachedSinePositionalEncoding(**positional_encoding)
        if 2 * self.positional_encoding.num_feats != self.embed_dims:
            raise ValueError('positional_encoding.num_feats * 2 must equal embed_dims')
        self.level_embed = nn.Parameter(torch.empty(num_feature_levels, self.embed_dims))
        normal_(self.level_embed)
        if ground_prior not in (None, 'denorm', 'camera_map'):
            raise ValueError(f"ground_prior must be None, 'denorm' or 'camera_map', got "
                             f'{ground_prior!r}')
        self.ground_prior = ground_prior
        if ground_depth_map not in ('pred', 'prior'):
            raise ValueError("ground_depth_map must be 'pred' or 'prior', got "
                             f'{ground_depth_map!r}')
        if ground_depth_map == 'prior' and ground_prior is None:
            raise ValueError("MonoGAE(ground_depth_map='prior') needs a ground_prior "
                             "('camera_map' or 'denorm')")
        self.ground_depth_map = ground_depth_map
        if cnn_autocast not in (None, 'bf16'):
            raise ValueError(f"cnn_autocast must be None or 'bf16', got {cnn_autocast!r}")
        self.cnn_autocast = cnn_autocast
        if ground_prior is not None and (self.ground_module is None or
                                         self.ground_module.out_channels != 4):
            raise ValueError(f'ground_prior={ground_prior!r} needs a ground module '
                             "predicting plane maps (ground_repr 'refined' or 'equation')")
        self.proposal_head = None
        if proposal_head is not None:
            proposal_head = dict(copy.deepcopy(proposal_head))
            proposal_head.setdefault('type', 'DenseProposalHead')
            proposal_head.update(num_classes=self.bbox_head.num_classes,
                                 embed_dims=self.embed_dims,
                                 num_angle_bins=self.bbox_head.num_angle_bins,
                                 num_keypoints=16 if getattr(
                                     self.bbox_head, 'with_keypoints', False) else 0,
                                 num_depth_outputs=max(3, getattr(
                                     self.bbox_head, 'num_depth_outputs', 3)))
            self.proposal_head = MODELS.build(proposal_head)
        else:
            self.query_embedding = nn.Embedding(num_queries, self.embed_dims * 2)
            self.reference_points_fc = nn.Linear(self.embed_dims, 2)
        self.fine_feature_index = fine_feature_index
        if fine_feature_index is not None and (
                self.proposal_head is None or
                getattr(self.proposal_head, 'fine_channels', None) is None):
            raise ValueError('MonoGAE: fine_feature_index needs a proposal_head with '
                             'fine_channels (the head that uses the fine feature)')
        if self.decoder_fine_level and fine_feature_index is None:
            raise ValueError('MonoGAE(decoder_fine_level=True) needs fine_feature_index '
                             'and a proposal_head with fine_channels (the fine map)')
        if getattr(self.bbox_head, 'refine_proposals', False) and \
                self.proposal_head is None:
            raise ValueError('MonoGAE: bbox_head.refine_proposals=True needs a '
                             'proposal_head (the dense predictions it refines)')
        self.denoising = check_denoising_cfg(denoising)
        if self.denoising is not None and not (
                self.proposal_head is not None and
                getattr(self.bbox_head, 'refine_proposals', False)):
            raise ValueError('MonoGAE: denoising needs a proposal_head and '
                             'bbox_head.refine_proposals=True (its queries are made '
                             'like the selected proposals)')
        self.one_to_many = check_one_to_many_cfg(one_to_many)
        if self.one_to_many is not None:
            if not (self.proposal_head is not None and
                    getattr(self.bbox_head, 'refine_proposals', False)):
                raise ValueError('MonoGAE: one_to_many needs a proposal_head and '
                                 'bbox_head.refine_proposals=True (its queries are '
                                 'selected proposals)')
            if self.denoising is not None:
                raise ValueError('MonoGAE: one_to_many and denoising cannot be combined '
                                 '(each appends its own queries); choose one')
        self._last_ground_shape: Optional[Tuple[int, int]] = None
        self._channels_last = False
        self._inference_only = False
        self._warned_no_denorm = False

    def init_weights(self) -> None:
        """Deformable-DETR initialisation of the transformer parts (backbone via its
        ``init_cfg``)."""
        super().init_weights()
        for coder in (self.encoder, self.decoder):
            for p in coder.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)
        for m in self.modules():
            if hasattr(m, 'sampling_offsets') and hasattr(m, 'init_weights'):
                m.init_weights()  # deformable attention (mmcv or plugin)
        normal_(self.level_embed)
        if self.proposal_head is None:
            xavier_init(self.reference_points_fc, distribution='uniform', bias=0.)
        # (the head's output layers are reset by its own init_weights, called above)

    # -------------------------------------------------------------- features
    def extract_feat(self, batch_inputs: Union[dict, Tensor]) -> Tuple[Tensor, ...]:
        """``{'imgs': (B, 3, H, W)}`` (or the tensor) -> neck levels (B, C, H_l, W_l)."""
        return self.extract_feats(batch_inputs)[0]

    def extract_feats(self, batch_inputs: Union[dict, Tensor]
                      ) -> Tuple[Tuple[Tensor, ...], Optional[Tensor]]:
        """-> (neck levels, the backbone's fine feature (``fine_feature_index``) or
        None)."""
        imgs = batch_inputs['imgs'] if isinstance(batch_inputs, dict) else batch_inputs
        if imgs is None or imgs.dim() != 4:
            raise ValueError('MonoGAE expects inputs["imgs"] of shape (B, 3, H, W)')
        amp = self.cnn_autocast == 'bf16' and imgs.device.type == 'cpu' and \
            not torch.is_autocast_enabled('cpu')
        with torch.autocast('cpu', dtype=torch.bfloat16, enabled=amp):
            if self._channels_last:
                imgs = imgs.contiguous(memory_format=torch.channels_last)
            outs = list(self.backbone(imgs))
            fine = outs.pop(self.fine_feature_index) \
                if self.fine_feature_index is not None else None
            feats = self.neck(tuple(outs))
        # float32 NCHW again after bf16 / channels-last (no-ops otherwise)
        feats = [f.float().contiguous() for f in feats]
        fine = fine.float().contiguous() if fine is not None else None
        if len(feats) < self.num_feature_levels:
            raise ValueError(f'neck gave {len(feats)} levels, num_feature_levels='
                             f'{self.num_feature_levels}')
        return tuple(feats), fine

    def optimize_for_inference(self, fuse_conv_bn: bool = True,
                               channels_last: bool = True) -> 'MonoGAE':
        """Inference-only rewrites of the CNN part that keep the results (equal
        within float32 rounding, tested):

        * ``fuse_conv_bn``: fold every eval-mode BatchNorm into the convolution
          before it (mmcv's ``fuse_conv_bn``), in the backbone, the neck and the
          ground module;
        * ``channels_last``: run backbone and neck in NHWC, the layout oneDNN's CPU
          convolutions prefer; their outputs are made contiguous (NCHW) again.

        Measured at 512x928 with ResNet-50 on 2 CPU threads: about 1.3x faster
        backbone (``tools/benchmark.py`` reports before and after). After the BN
        fusion the model can no longer be trained: :meth:`loss` raises.

        Returns:
            self (in eval mode).
        """
        from mmcv.cnn import fuse_conv_bn as _fuse
        self.eval()
        if fuse_conv_bn:
            for part in (self.backbone, self.neck, self.ground_module):
                if part is not None:
                    _fuse(part)
            self._inference_only = True
        if channels_last:
            self.backbone.to(memory_format=torch.channels_last)
            self.neck.to(memory_format=torch.channels_last)
            self._channels_last = True
        return self

    # ----------------------------------------------------------- transformer
    def pre_transformer(self, mlvl_feats: Tuple[Tensor, ...],
                        batch_data_samples: Optional[List] = None,
                        input_shape: Optional[Tuple[int, int]] = None
                        ) -> Tuple[Dict, Dict, Dict]:
        """Flatten levels; masks, positional/level embeddings, valid ratios.

        Returns ``(encoder_inputs, decoder_inputs, ground_inputs)``; masks are None when
        no image of the batch is padded (the usual case: pad_size_divisor=32 and one
        input size).
        """
        feats = mlvl_feats[:self.num_feature_levels]
        bsz = feats[0].shape[0]
        masks = None
        if batch_data_samples is not None:
            in_h, in_w = batch_data_samples[0].metainfo.get('batch_input_shape',
                                                            input_shape)
            shapes = [ds.metainfo.get('img_shape', (in_h, in_w))[:2]
                      for ds in batch_data_samples]
            if any(s[0] != in_h or s[1] != in_w for s in shapes):
                masks = feats[0].new_ones((bsz, in_h, in_w))
                for i, (h, w) in enumerate(shapes):
                    masks[i, :h, :w] = 0
        feat_flat, pos_flat, mask_flat, lvl_masks, spatial_shapes = [], [], [], [], []
        for lvl, feat in enumerate(feats):
            b, c, h, w = feat.shape
            if masks is not None:
                m = _level_mask(masks, h, w)
                pos = self.positional_encoding(m)
                mask_flat.append(m.flatten(1))
                lvl_masks.append(m)
            else:
                pos = self.positional_encoding(None, input=feat)
            feat_flat.append(feat.flatten(2).transpose(1, 2))
            pos_flat.append(pos.flatten(2).transpose(1, 2) + self.level_embed[lvl].view(1, 1, -1))
            spatial_shapes.append((h, w))
        feat_flat = torch.cat(feat_flat, 1)
        pos_flat = torch.cat(pos_flat, 1)
        mask_flat = torch.cat(mask_flat, 1) if masks is not None else None
        spatial_shapes = torch.as_tensor(spatial_shapes, dtype=torch.long,
                                         device=feat_flat.device)
        level_start_index = torch.cat((spatial_shapes.new_zeros((1, )),
                                       spatial_shapes.prod(1).cumsum(0)[:-1]))
        if masks is not None:
            valid_ratios = torch.stack([_get_valid_ratio(m) for m in lvl_masks], 1)
        else:
            valid_ratios = feat_flat.new_ones(bsz, len(feats), 2)
        enc = dict(feat=feat_flat, feat_mask=mask_flat, feat_pos=pos_flat,
                   spatial_shapes=spatial_shapes, level_start_index=level_start_index,
                   valid_ratios=valid_ratios)
        dec = dict(memory_mask=mask_flat, spatial_shapes=spatial_shapes,
                   level_start_index=level_start_index, valid_ratios=valid_ratios)
        if masks is not None:
            dec['input_mask'] = masks
        ground = dict(mask=lvl_masks[self.ground_level] if masks is not None else None)
        return enc, dec, ground

    @staticmethod
    def append_value_level(dec_in: Dict, feat: Tensor, grid: Tuple[int, int]) -> Dict:
        """The decoder inputs ``dec_in`` with one more value level for its deformable
        cross-attention: ``feat`` (B, h * w, C) tokens of an (h, w) map of the network
        input (row-major), after the encoder's levels.  Extends ``memory``,
        ``spatial_shapes``, ``level_start_index``, ``valid_ratios`` and, for padded
        batches (``input_mask`` (B, H, W), 1 = padding), ``memory_mask``."""
        h, w = (int(v) for v in grid)
        out = dict(dec_in)
        shapes = dec_in['spatial_shapes']
        out['memory'] = torch.cat([dec_in['memory'], feat], 1)
        out['level_start_index'] = torch.cat(
            [dec_in['level_start_index'], shapes.prod(1).sum().reshape(1)])
        out['spatial_shapes'] = torch.cat([shapes, shapes.new_tensor([[h, w]])])
        mask = dec_in.get('input_mask')
        if mask is not None:
            m = _level_mask(mask, h, w)
            out['memory_mask'] = torch.cat([dec_in['memory_mask'], m.flatten(1)], 1)
            ratio = _get_valid_ratio(m)[:, None]
        else:
            ratio = dec_in['valid_ratios'].new_ones(feat.shape[0], 1, 2)
        out['valid_ratios'] = torch.cat([dec_in['valid_ratios'], ratio], 1)
        return out

    def ground_prior_planes(self, batch_data_samples: Optional[List],
                            like: Tensor) -> Optional[Tensor]:
        """(B, 4) unit-normal calibrated planes of the network inputs (``denorm``) when
        ``ground_prior='denorm'``, the B camera ground maps (4, Hg_i, Wg_i) when
        ``'camera_map'`` (the ground module pads them to its grid), else None."""
        if self.ground_prior is None:
            return None
        if self.ground_prior == 'camera_map':
            return self._camera_prior_maps(batch_data_samples, like)
        if batch_data_samples is None:
            raise ValueError("MonoGAE(ground_prior='denorm') needs the data samples' "
                             "metainfo['denorm']")
        planes = []
        for ds in batch_data_samples:
            den = ds.metainfo.get('denorm', None)
            if den is None:
                if self.training:
                    raise KeyError(f"sample {ds.metainfo.get('sample_idx', '?')}: "
                                   "ground_prior='denorm' needs metainfo['denorm']")
                # inference on a frame without calibration: the module's fixed
                # offset (a level camera), said once
                if not self._warned_no_denorm:
                    print_log('MonoGAE: a frame has no ground plane (denorm); its plane '
                              'map starts from the fixed default instead of the '
                              'calibration (pass denorm for roadside cameras)',
                              logger='current', level=logging.WARNING)
                    self._warned_no_denorm = True
                den = self.ground_module.map_offset
            planes.append(torch.as_tensor(den, dtype=like.dtype,
                                          device=like.device).reshape(4))
        planes = torch.stack(planes)
        return planes / planes[:, :3].norm(dim=1, keepdim=True).clamp(min=1e-6)

    def _camera_prior_maps(self, batch_data_samples: Optional[List], like: Tensor
                           ) -> List[Tensor]:
        if batch_data_samples is None:
            raise ValueError("MonoGAE(ground_prior='camera_map') needs the data samples' "
                             'ground_prior_map')
        maps = []
        for ds in batch_data_samples:
            m = ds.get('ground_prior_map', None)
            if m is None:
                raise KeyError(f"sample {ds.metainfo.get('sample_idx', '?')}: "
                               "ground_prior='camera_map' needs data_sample.ground_prior_map "
                               '(GenerateCameraGroundPrior in the pipeline, after the '
                               'augmentations)')
            maps.append(torch.as_tensor(m).to(device=like.device, dtype=like.dtype))
        return maps

    def forward_ground(self, mlvl_feats: Tuple[Tensor, ...],
                       mask: Optional[Tensor] = None,
                       prior: Optional[Tensor] = None) -> Dict[str, Optional[Tensor]]:
        """Ground branch (see ``GroundFeatureModule.forward``); empty outputs if off."""
        if self.ground_module is None:
            return dict(ground_embed=None, ground_pos=None, ground_mask=None,
                        ground_map=None)
        out = self.ground_module(mlvl_feats, mask, prior=prior)
        self._last_ground_shape = tuple(out['ground_feat'].shape[-2:])
        return out

    def forward_encoder(self, feat: Tensor, feat_mask: Optional[Tensor], feat_pos: Tensor,
                        spatial_shapes: Tensor, level_start_index: Tensor,
                        valid_ratios: Tensor) -> Dict[str, Tensor]:
        memory = self.encoder(query=feat, query_pos=feat_pos, key_padding_mask=feat_mask,
                              spatial_shapes=spatial_shapes,
                              level_start_index=level_start_index,
                              valid_ratios=valid_ratios)
        return dict(memory=memory)

    def pre_decoder(self, memory: Tensor, spatial_shapes: Optional[Tensor] = None,
                    level_start_index: Optional[Tensor] = None,
                    batch_data_samples: Optional[List] = None,
                    ground_map: Optional[Tensor] = None,
                    fine_feat: Optional[Tensor] = None,
                    gts: Optional[List[Dict[str, Tensor]]] = None) -> Tuple[Dict, Dict]:
        """Queries ``query_pos, query`` (B, Q, C) and reference centres (B, Q, 2):
        learnable (the paper), or with a ``proposal_head`` selected from the dense
        predictions on the encoder tokens (returned as ``dense_outs`` for its loss
        and for ``test_cfg.output='dense'``).  In training with ``denoising`` and the
        batch's encoded targets ``gts``, the denoising queries follow the selected
        ones (with the decoder's ``self_attn_mask``; ``dn`` for the head's loss)."""
        if self.proposal_head is not None:
            metas = [ds.metainfo for ds in batch_data_samples]
            dense = self.proposal_head(memory, spatial_shapes, level_start_index, metas,
                                       self.bbox_head, ground_map=ground_map,
                                       fine_feat=fine_feat)
            sel = self.proposal_head.select_queries(dense, self.num_queries)
            head_in = dict(dense_outs=dense)
            if getattr(self.bbox_head, 'refine_proposals', False):
                head_in['proposals'] = sel['proposals']
            dec = dict(query=sel['query'], query_pos=sel['query_pos'], memory=memory,
                       reference_points=sel['reference_points'],
                       reference_lrtb=sel['reference_lrtb'])
            if self.training and self.denoising is not None and gts is not None:
                self._add_denoising_queries(dec, head_in, dense, gts, metas)
            if self.training and self.one_to_many is not None and gts is not None:
                self._add_one_to_many_queries(dec, head_in, dense)
            return dec, head_in
        bsz = memory.shape[0]
        query_pos, query = torch.split(self.query_embedding.weight, self.embed_dims, dim=1)
        query_pos = query_pos.unsqueeze(0).expand(bsz, -1, -1)
        query = query.unsqueeze(0).expand(bsz, -1, -1)
        reference_points = self.reference_points_fc(query_pos).sigmoid()
        return dict(query=query, query_pos=query_pos, memory=memory,
                    reference_points=reference_points), dict()

    @staticmethod
    def _append_queries(dec: Dict, head_in: Dict, extra: Dict) -> int:
        """Append the queries ``extra`` (``query``, ``query_pos``, ``reference_points``,
        ``reference_lrtb``, ``proposals``) after the selected ones in the decoder
        inputs ``dec`` and the head's ``proposals`` (in place); returns how many
        queries there were before."""
        num_matching = dec['query'].shape[1]
        for key in ('query', 'query_pos', 'reference_points', 'reference_lrtb'):
            dec[key] = torch.cat([dec[key], extra[key]], 1)
        head_in['proposals'] = {k: torch.cat([v, extra['proposals'][k]], 1)
                                for k, v in head_in['proposals'].items()}
        return num_matching

    def _add_denoising_queries(self, dec: Dict, head_in: Dict, dense: Dict,
                               gts: List[Dict[str, Tensor]], metas: List[dict]) -> None:
        """Append the denoising queries to the selected ones (in place)."""
        cfg = self.denoising
        dn = self.proposal_head.denoising_queries(
            dense, gts, metas, num_groups=cfg['num_groups'],
            center_noise=cfg['center_noise'], extent_noise=cfg['extent_noise'])
        if dn is None:  # no object in the batch
            return
        num_matching = self._append_queries(dec, head_in, dn)
        dec['self_attn_mask'] = denoising_attn_mask(
            num_matching, cfg['num_groups'], dn['group_size'], device=dec['query'].device)
        head_in['dn'] = dict(num_matching=num_matching, b_idx=dn['b_idx'],
                             q_idx=dn['q_idx'], g_idx=dn['g_idx'],
                             loss_weight=cfg['loss_weight'])

    def _add_one_to_many_queries(self, dec: Dict, head_in: Dict, dense: Dict) -> None:
        """Append the one-to-many set (the top ``one_to_many.num_queries`` cells)
        to the selected queries (in place), with the decoder's ``self_attn_mask``
        that keeps the two sets apart and ``o2m`` for the head's loss."""
        cfg = self.one_to_many
        extra = self.proposal_head.select_queries(dense, cfg['num_queries'])
        num_matching = self._append_queries(dec, head_in, extra)
        dec['self_attn_mask'] = hybrid_attn_mask(
            num_matching, extra['query'].shape[1], device=dec['query'].device)
        head_in['o2m'] = dict(num_matching=num_matching, repeat=cfg['repeat'],
                              loss_weight=cfg['loss_weight'])

    def forward_decoder(self, query: Tensor, query_pos: Tensor, memory: Tensor,
                        memory_mask: Optional[Tensor], reference_points: Tensor,
                        spatial_shapes: Tensor, level_start_index: Tensor,
                        valid_ratios: Tensor, ground_embed: Optional[Tensor] = None,
                        ground_pos: Optional[Tensor] = None,
                        ground_mask: Optional[Tensor] = None,
                        reference_lrtb: Optional[Tensor] = None,
                        self_attn_mask: Optional[Tensor] = None) -> Dict[str, Tensor]:
        hidden_states, references = self.decoder(
            query=query, query_pos=query_pos, value=memory, key_padding_mask=memory_mask,
            reference_points=reference_points, reference_lrtb=reference_lrtb,
            spatial_shapes=spatial_shapes,
            level_start_index=level_start_index, valid_ratios=valid_ratios,
            ground_embed=ground_embed, ground_pos=ground_pos, ground_mask=ground_mask,
            reg_branches=self.bbox_head.reg_branches if self.with_box_refine else None,
            lrtb_residual=bool(getattr(self.bbox_head, 'refine_proposals', False)),
            self_attn_mask=self_attn_mask)
        return dict(hidden_states=hidden_states, references=references)

    def forward_transformer(self, mlvl_feats: Tuple[Tensor, ...],
                            batch_data_samples: Optional[List] = None,
                            input_shape: Optional[Tuple[int, int]] = None,
                            fine_feat: Optional[Tensor] = None,
                            gts: Optional[List[Dict[str, Tensor]]] = None
                            ) -> Tuple[Dict, Dict]:
        """pre_transformer -> forward_ground -> forward_encoder -> pre_decoder ->
        forward_decoder.  Returns ``(head_inputs, ground_outputs)``; ``gts`` (the
        encoded targets, training) feed the denoising queries."""
        enc_in, dec_in, ground_in = self.pre_transformer(mlvl_feats, batch_data_samples,
                                                         input_shape)
        ground_out = self.forward_ground(
            mlvl_feats, prior=self.ground_prior_planes(batch_data_samples, mlvl_feats[0]),
            **ground_in)
        enc_out = self.forward_encoder(**enc_in)
        # the plane map of the heads' ground-plane depth candidates
        depth_map = ground_out.get('prior_map' if self.ground_depth_map == 'prior'
                                   else 'ground_map')
        if self.proposal_head is not None:
            enc_out.update(spatial_shapes=enc_in['spatial_shapes'],
                           level_start_index=enc_in['level_start_index'],
                           batch_data_samples=batch_data_samples,
                           ground_map=depth_map, fine_feat=fine_feat,
                           gts=gts)
        tmp_dec_in, head_in = self.pre_decoder(**enc_out)
        dec_in.update(tmp_dec_in)
        if self.decoder_fine_level:
            dense = head_in['dense_outs']
            dec_in = self.append_value_level(dec_in, dense['feat'], dense['grid'])
        dec_in.pop('input_mask', None)
        dec_in.update(ground_embed=ground_out['ground_embed'],
                      ground_pos=ground_out['ground_pos'],
                      ground_mask=ground_out['ground_mask'])
        head_in.update(self.forward_decoder(**dec_in))
        if getattr(self.bbox_head, 'depth_from_ground', None) is not None:
            head_in['ground_map'] = depth_map
        return head_in, ground_out

    def _run(self, batch_inputs, batch_data_samples, gts=None):
        imgs = batch_inputs['imgs'] if isinstance(batch_inputs, dict) else batch_inputs
        feats, fine = self.extract_feats(batch_inputs)
        return self.forward_transformer(feats, batch_data_samples, tuple(imgs.shape[-2:]),
                                        fine_feat=fine, gts=gts)

    # ------------------------------------------------------------ entry points
    def loss(self, batch_inputs: Union[dict, Tensor],
             batch_data_samples: List) -> Dict[str, Tensor]:
        if self._inference_only:
            raise RuntimeError('MonoGAE.loss: the model was rewritten by '
                               'optimize_for_inference(fuse_conv_bn=True) (BatchNorm '
                               'folded into the convolutions) and cannot be trained; '
                               'build a fresh model for training')
        # the batch's targets, encoded once for the decoder head, the proposal head
        # and the denoising queries
        gts = self.bbox_head._collect_gt(batch_data_samples)
        head_in, ground_out = self._run(batch_inputs, batch_data_samples, gts=gts)
        dense = head_in.pop('dense_outs', None)
        losses = self.bbox_head.loss(**head_in, batch_data_samples=batch_data_samples,
                                     gts=gts)
        if dense is not None:
            losses.update(self.proposal_head.loss(
                dense, gts, [ds.metainfo for ds in batch_data_samples], self.bbox_head))
        if self.ground_module is not None:
            losses.update(self.ground_module.loss(ground_out['ground_map'],
                                                  batch_data_samples))
        return losses

    def predict(self, batch_inputs: Union[dict, Tensor], batch_data_samples: List,
                rescale: bool = True) -> List:
        head_in, ground_out = self._run(batch_inputs, batch_data_samples)
        dense = head_in.pop('dense_outs', None)
        if dense is not None and (self.test_cfg or {}).get('output', 'decoder') == 'dense':
            res3d, res2d = self.bbox_head.predict_by_feat(
                self.proposal_head.predictions(dense),
                [ds.metainfo for ds in batch_data_samples], rescale=rescale,
                ground_map=head_in.get('ground_map'))
        else:
            res3d, res2d = self.bbox_head.predict(**head_in,
                                                  batch_data_samples=batch_data_samples,
                                                  rescale=rescale)
        for r3, r2, ds in zip(res3d, res2d, batch_data_samples):
            if rescale and ds.metainfo.get('cam_perturbation', None) is not None:
                undo_camera_perturbation(r3, r2, ds.metainfo)
        samples = self.add_pred_to_datasample(batch_data_samples, res3d, res2d)
        if ground_out.get('ground_map') is not None:
            for ds, gmap in zip(samples, ground_out['ground_map']):
                ds.pred_ground_map = gmap.detach()
        attn = self.get_ground_attn_weights()
        from_decoder = dense is None or \
            (self.test_cfg or {}).get('output', 'decoder') != 'dense'
        if attn and attn[-1] is not None and from_decoder:
            # last decoder layer, mean over heads, rows of the predicted queries
            last = attn[-1].detach().mean(1)  # (B, Q, Hg*Wg)
            for b, (ds, r3) in enumerate(zip(samples, res3d)):
                ds.pred_ground_attn = last[b, r3.query_index]
                # the first queries' maps too, for frames without any detection
                ds.query_ground_attn = last[b, :4]
        return samples

    def _forward(self, batch_inputs: Union[dict, Tensor],
                 batch_data_samples: Optional[List] = None) -> Dict[str, Tensor]:
        """'tensor' mode: raw head outputs of all decoder layers (L, B, Q, ...) and
        ``ground_map`` (no post-processing)."""
        head_in, ground_out = self._run(batch_inputs, batch_data_samples)
        head_in.pop('dense_outs', None)
        outs = self.bbox_head(**head_in)
        outs['ground_map'] = ground_out.get('ground_map')
        return outs

    # ------------------------------------------------------------ visualisation
    def get_ground_attn_weights(self) -> Optional[List[Optional[Tensor]]]:
        """Ground cross-attention weights of the last forward, one entry per decoder
        layer, each (B, num_heads, Q, Hg*Wg) (reshape the last axis with
        :attr:`ground_shape`), or None when there is no ground cross-attention.  Weights
        are kept in eval mode by default; set ``keep_ground_attn_weights(True)`` to keep
        them in training mode too."""
        return self.decoder.ground_attn_weights()

    def keep_ground_attn_weights(self, keep: Optional[bool] = True) -> None:
        """True: always keep the weights; False: never; None: only in eval mode."""
        for layer in self.decoder.layers:
            if layer.with_ground_attn:
                layer.ground_attn.keep_attn_weights = keep

    @property
    def ground_shape(self) -> Optional[Tuple[int, int]]:
        """(Hg, Wg) of the last forward's ground grid."""
        return self._last_ground_shape

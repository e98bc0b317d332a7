"""Roadside monocular 3D datasets (DAIR-V2X-I, Rope3D) on mmdet3d's ``Det3DDataset``.

Info files come from ``tools/create_data.py`` (layout in
:mod:`monogae.datasets.converters.common`).  Per frame the pipeline's ``results`` get:

* ``img_path``, ``cam2img`` (float64 4x4 ndarray; ``LoadImageFromFileMono3D`` copies
  it from ``images.CAM2``), ``lidar2cam`` (4x4), ``lidar2img``;
* ``denorm``: float32 ``(4,)`` ground plane (unit normal, b < 0, d = camera height);
* ``sample_idx``, ``frame_id``;
* with ``camera_ground_points``: ``ground_points`` (N, 3) float32, the camera-frame
  ground points of the frame's camera (:mod:`monogae.ground.camera_prior`; without
  the frame's own objects, for a training frame; empty for a camera the file does not
  hold), and ``camera_key`` (None for such a camera);
* ``ann_info`` (training) / ``eval_ann_info`` (test mode) with ``gt_bboxes_3d``
  (``CameraInstance3DBoxes``, bottom-centre origin ``(0.5, 1.0, 0.5)``),
  ``gt_labels_3d``, ``gt_bboxes``, ``gt_bboxes_labels``, ``centers_2d``, ``depths``
  and the per-instance ``truncated``, ``occluded``, ``alpha``, ``difficulty``,
  ``fine_type``.  Frames without objects give empty arrays of the right shapes.
"""
from __future__ import annotations

import logging
import os.path as osp
from typing import Callable, List, Optional, Union

import numpy as np
from mmdet3d.datasets import Det3DDataset
from mmdet3d.registry import DATASETS
from mmdet3d.structures import CameraInstance3DBoxes
from mmengine.fileio import load
from mmengine.logging import print_log

from ..ground.camera_prior import (load_camera_ground_points, match_camera,
                                   points_without_frame)
from ..threads import single_thread_blas
from .converters.dair_v2x_i import CLASSES as DAIR_CLASSES
from .converters.rope3d import CLASSES as ROPE3D_CLASSES
from .sample_cache import SampleCache

__all__ = ['RoadsideMono3DDataset', 'DairV2XIDataset', 'Rope3DDataset']


class RoadsideMono3DDataset(Det3DDataset):
    """Common base: camera boxes, one camera (``CAM2``), FOV image-based loading.

    Args (besides mmdet3d's ``Det3DDataset``):
        camera_ground_points: file of the fixed cameras' ground points (written by
            ``tools/create_data.py`` from the training split, next to the info files;
            relative to ``data_root`` unless absolute).  Each frame then carries its
            camera's points as ``ground_points`` (for ``GenerateCameraGroundPrior``);
            frames of cameras the file does not hold get none (their prior is the
            calibrated plane), counted and logged once.
    """

    METAINFO = {'classes': ()}

    def __init__(self,
                 data_root: str,
                 ann_file: str,
                 pipeline: List[Union[dict, Callable]] = [],
                 modality: dict = dict(use_camera=True, use_lidar=False),
                 default_cam_key: str = 'CAM2',
                 load_type: str = 'fov_image_based',
                 box_type_3d: str = 'Camera',
                 filter_empty_gt: bool = True,
                 test_mode: bool = False,
                 camera_ground_points: Optional[str] = None,
                 cache_samples: bool = False,
                 **kwargs) -> None:
        self.camera_ground_points = camera_ground_points
        self._cameras = None
        self._sample_cache = None
        if camera_ground_points is not None:
            path = camera_ground_points
            if not osp.isabs(path) and data_root:
                path = osp.join(data_root, path)
            self.camera_ground_points = path
            self._cameras = load_camera_ground_points(path)
        if load_type != 'fov_image_based':
            raise ValueError(f"{type(self).__name__}: only load_type='fov_image_based' is "
                             f'supported (one camera per frame), got {load_type!r}')
        if str(box_type_3d).lower() != 'camera':
            raise ValueError(f"{type(self).__name__}: box_type_3d must be 'Camera', got "
                             f'{box_type_3d!r}')
        self.load_type = load_type
        super().__init__(data_root=data_root, ann_file=ann_file, pipeline=pipeline,
                         modality=modality, default_cam_key=default_cam_key,
                         box_type_3d=box_type_3d, filter_empty_gt=filter_empty_gt,
                         test_mode=test_mode, **kwargs)
        # Det3DDataset writes these into a copy of the metainfo (a no-op): store them
        self._metainfo['box_type_3d'] = box_type_3d
        self._metainfo['label_mapping'] = self.label_mapping
        self._sample_cache = SampleCache(self.pipeline, f'{type(self).__name__} '
                                         f'({self.ann_file})') if cache_samples else None

    # ------------------------------------------------------------------ loading
    def load_data_list(self) -> List[dict]:
        """Load and validate the info file (clear errors naming the file)."""
        name = type(self).__name__
        if not osp.isfile(self.ann_file):
            raise FileNotFoundError(f'{name}: info file {self.ann_file} not found '
                                    '(create it with tools/create_data.py)')
        try:
            annotations = load(self.ann_file)
        except Exception as err:  # corrupt pickle, wrong format ...
            raise ValueError(f'{name}: cannot read info file {self.ann_file}: {err}') from err
        if not isinstance(annotations, dict) or 'data_list' not in annotations \
                or 'metainfo' not in annotations:
            raise ValueError(f'{name}: {self.ann_file} is not an mmdet3d 1.x info file '
                             '(needs "metainfo" and "data_list")')
        file_classes = tuple(annotations['metainfo'].get('classes', ()))
        if file_classes and file_classes != tuple(self.METAINFO['classes']):
            raise ValueError(f'{name}: {self.ann_file} has classes {file_classes}, expected '
                             f'{tuple(self.METAINFO["classes"])} (wrong dataset type?)')
        for k, v in annotations['metainfo'].items():
            self._metainfo.setdefault(k, v)
        data_list = []
        for raw in annotations['data_list']:
            data_list.append(self.parse_data_info(raw))
        if self._cameras is not None:
            unknown = sum(d['camera_key'] is None for d in data_list)
            if unknown:
                print_log(f'{name}: {unknown} of {len(data_list)} frames of {self.ann_file} '
                          f'are of cameras without ground points in '
                          f'{self.camera_ground_points}: their camera ground prior is the '
                          'calibrated plane', logger='current', level=logging.WARNING)
        return data_list

    def get_data_info(self, idx: int) -> dict:
        """The frame's info, keeping the info file's own ``sample_idx``.

        mmengine's ``BaseDataset.get_data_info`` overwrites ``sample_idx`` with the
        position in the dataset; the metrics match predictions to the info file's frames
        by the file's ``sample_idx``, so it is restored here.
        """
        info = super().get_data_info(idx)
        if 'info_sample_idx' in info:
            info['sample_idx'] = info['info_sample_idx']
        if self._cameras is not None:
            entry = self._cameras.get(info['camera_key'])
            # a training frame's prior leaves its own objects out, as a test frame's
            info['ground_points'] = np.zeros((0, 3), np.float32) if entry is None else \
                points_without_frame(entry, info.get('sample_idx')).copy()
        return info

    def _where(self, info: dict) -> str:
        return f'{self.ann_file} frame {info.get("frame_id", info.get("sample_idx"))}'

    def parse_data_info(self, info: dict) -> dict:
        where = self._where(info)
        try:
            cam = info['images'][self.default_cam_key]
        except (KeyError, TypeError):
            raise ValueError(f'{where}: no images.{self.default_cam_key}') from None
        for key in ('cam2img', 'lidar2cam'):
            if key not in cam:
                raise ValueError(f'{where}: images.{self.default_cam_key}.{key} is missing')
            m = np.asarray(cam[key], dtype=np.float64)
            if m.shape != (4, 4) or not np.all(np.isfinite(m)):
                raise ValueError(f'{where}: images.{self.default_cam_key}.{key} must be a '
                                 f'finite 4x4 matrix, got shape {m.shape}')
            cam[key] = m
        if 'denorm' not in info:
            raise ValueError(f'{where}: field "denorm" is missing')
        denorm = np.asarray(info['denorm'], dtype=np.float32).reshape(-1)
        if denorm.shape != (4,) or not np.all(np.isfinite(denorm)):
            raise ValueError(f'{where}: "denorm" must be 4 finite numbers, got {info["denorm"]!r}')
        if self.camera_ground_points is not None:
            # the key of the file's camera (from the info's own values, as the file was
            # written), None for a camera it does not hold
            info['camera_key'] = match_camera(self._cameras, cam['cam2img'],
                                              np.asarray(info['denorm'], np.float64))
        info['denorm'] = denorm
        info.setdefault('instances', [])
        if 'sample_idx' in info:
            info['info_sample_idx'] = info['sample_idx']
        info = super().parse_data_info(info)
        # img_path is relative to the info file's folder and may contain '..'
        info['img_path'] = osp.normpath(info['img_path'])
        info['images'][self.default_cam_key]['img_path'] = info['img_path']
        return info

    def parse_ann_info(self, info: dict) -> dict:
        ann = super().parse_ann_info(info)
        if ann is None:
            ann = dict(
                gt_bboxes_3d=np.zeros((0, 7), dtype=np.float32),
                gt_labels_3d=np.zeros(0, dtype=np.int64),
                gt_bboxes=np.zeros((0, 4), dtype=np.float32),
                gt_bboxes_labels=np.zeros(0, dtype=np.int64),
                centers_2d=np.zeros((0, 2), dtype=np.float32),
                depths=np.zeros(0, dtype=np.float32),
                truncated=np.zeros(0, dtype=np.float64),
                occluded=np.zeros(0, dtype=np.int64),
                alpha=np.zeros(0, dtype=np.float64),
                difficulty=np.zeros(0, dtype=np.int64),
                fine_type=np.zeros(0, dtype='<U1'),
            )
        ann = self._remove_dontcare(ann)
        boxes = np.asarray(ann['gt_bboxes_3d'], dtype=np.float32).reshape(-1, 7)
        if not np.all(np.isfinite(boxes)) or np.any(boxes[:, 3:6] <= 0):
            raise ValueError(f'{self._where(info)}: bbox_3d with NaN or non-positive size')
        ann['gt_bboxes_3d'] = CameraInstance3DBoxes(boxes, box_dim=7, origin=(0.5, 1.0, 0.5))
        ann['gt_bboxes'] = ann['gt_bboxes'].reshape(-1, 4)
        ann['centers_2d'] = ann['centers_2d'].reshape(-1, 2)
        return ann

    def prepare_data(self, index: int):
        """As mmdet3d, but a failing pipeline (e.g. a missing or corrupt image) raises an
        error naming the frame and the image file.  The pipeline runs with one BLAS
        thread (``monogae.threads``: its geometry is on tiny matrices)."""
        try:
            with single_thread_blas():
                return self._prepare(index)
        except Exception as err:
            info = self.get_data_info(index)
            raise RuntimeError(
                f'{type(self).__name__}: cannot prepare {self._where(info)} '
                f'(image {info.get("img_path")}): {_image_problem(info.get("img_path"), err)}'
            ) from err

    def _prepare(self, index: int):
        if self._sample_cache is not None:
            return self._sample_cache.get(
                int(index), lambda pipeline: self._prepare_with(pipeline, index))
        return super().prepare_data(index)

    def _prepare_with(self, pipeline, index: int):
        """``Det3DDataset.prepare_data`` with another pipeline (the sample cache's)."""
        own = self.pipeline
        self.pipeline = pipeline
        try:
            return super().prepare_data(index)
        finally:
            self.pipeline = own

    @property
    def sample_cache(self) -> Optional[SampleCache]:
        """The cache of prepared frames (``cache_samples=True``), else None."""
        return self._sample_cache


def _image_problem(img_path, err: Exception) -> str:
    """The reason of a pipeline failure, in words when the image itself is the problem.

    (Reliability fix, issue 8.)  mmdet3d's ``LoadImageFromFileMono3D`` does not check
    what ``mmcv.imfrombytes`` returns, so an undecodable file (corrupt, truncated, not
    an image) surfaces as ``'NoneType' object has no attribute 'shape'`` and an empty
    one as an OpenCV assertion.  Only on this error path the file is checked again.
    """
    reason = f'{type(err).__name__}: {err}'
    if not img_path or isinstance(err, FileNotFoundError):
        return reason
    try:
        import mmcv
        from mmengine.fileio import get
        data = get(img_path)
        if len(data) == 0:
            return f'the image file is empty (0 bytes) ({reason})'
        if mmcv.imfrombytes(data) is None:
            return (f'the image file cannot be decoded: corrupt, truncated or not an image '
                    f'({len(data)} bytes) ({reason})')
    except Exception:  # noqa: BLE001 - keep the original reason
        pass
    return reason


@DATASETS.register_module()
class DairV2XIDataset(RoadsideMono3DDataset):
    """DAIR-V2X-I single-infrastructure-side, classes as in the DAIR-V2X benchmark
    (Car = car/van/truck/bus; Cyclist = cyclist/tricyclist/motorcyclist)."""
    METAINFO = {
        'classes': DAIR_CLASSES,
        'palette': [(255, 158, 0), (0, 0, 230), (220, 20, 60)],
    }


@DATASETS.register_module()
class Rope3DDataset(RoadsideMono3DDataset):
    """Rope3D, classes as in the Rope3D benchmark (Big_Vehicle = truck/bus)."""
    METAINFO = {
        'classes': ROPE3D_CLASSES,
        'palette': [(255, 158, 0), (255, 99, 71), (0, 0, 230), (220, 20, 60)],
    }

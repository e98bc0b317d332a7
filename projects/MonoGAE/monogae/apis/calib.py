"""Readers of a fixed roadside camera's calibration and ground plane.

Formats (the datasets' own):
* Rope3D calibration text: one line ``P2: p00 p01 ... p23`` (3x4, row-major).
* Rope3D ground plane (``denorm``) text: one line ``a b c d`` (convention of
  docs/conventions.md; it is normalised and oriented on reading), read by the owner
  of that format, :func:`monogae.ground.load_denorm`.
* DAIR-V2X-I ``calib/camera_intrinsic/{id}.json``: ``cam_K`` (9 numbers, row-major);
  a 3x4 ``P`` is used when ``cam_K`` is absent.
* A JSON with a ``denorm``/``ground_plane`` key (4 numbers) or a ``.txt`` as above
  for the plane.
Every reader raises ``CalibrationError`` naming the file and the field at fault.
"""
import json
import os.path as osp

import numpy as np


class CalibrationError(ValueError):
    """A calibration or ground-plane file that cannot be used."""


def _numbers(values, path, field, count):
    try:
        arr = np.asarray([float(v) for v in values], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f'{path}: field {field!r} is not numeric ({e})') from None
    if arr.size != count:
        raise CalibrationError(f'{path}: field {field!r} has {arr.size} numbers, '
                               f'expected {count}')
    if not np.isfinite(arr).all():
        raise CalibrationError(f'{path}: field {field!r} has non-finite values')
    return arr


def _check_file(path):
    if not osp.isfile(path):
        raise CalibrationError(f'{path}: file not found')


def _read_text(path):
    _check_file(path)
    with open(path) as f:
        return f.read()


def _read_json(path):
    try:
        return json.loads(_read_text(path))
    except json.JSONDecodeError as e:
        raise CalibrationError(f'{path}: malformed JSON ({e})') from None


def read_cam2img(path):
    """Intrinsics of a calibration file as a 4x4 ``cam2img`` (float64)."""
    if str(path).endswith('.json'):
        data = _read_json(path)
        if not isinstance(data, dict):
            raise CalibrationError(f'{path}: expected a JSON object with "cam_K"')
        if 'cam_K' in data:
            P = np.zeros((3, 4))
            P[:, :3] = _numbers(np.ravel(data['cam_K']), path, 'cam_K', 9).reshape(3, 3)
        elif 'P' in data:
            P = _numbers(np.ravel(data['P']), path, 'P', 12).reshape(3, 4)
        else:
            raise CalibrationError(f'{path}: no "cam_K" or "P" field')
    else:
        P = None
        for line in _read_text(path).splitlines():
            key, _, rest = line.partition(':')
            if key.strip() in ('P2', 'P'):
                P = _numbers(rest.split(), path, key.strip(), 12).reshape(3, 4)
                break
        if P is None:
            raise CalibrationError(f'{path}: no "P2:" line')
    if P[0, 0] <= 0 or P[1, 1] <= 0 or abs(P[2, 2] - 1) > 1e-6:
        raise CalibrationError(f'{path}: intrinsics are not a camera matrix '
                               f'(fx={P[0, 0]}, fy={P[1, 1]}, P[2,2]={P[2, 2]})')
    K = np.eye(4)
    K[:3, :4] = P
    return K


def read_denorm(path):
    """Ground plane ``(4,)`` of a ``denorm`` text or JSON file, normalised, ``b < 0``."""
    from monogae.ground import load_denorm, normalize_plane
    if str(path).endswith('.json'):
        data = _read_json(path)
        key = next((k for k in ('denorm', 'ground_plane', 'plane') if isinstance(data, dict)
                    and k in data), None)
        if key is None:
            raise CalibrationError(f'{path}: no "denorm" field')
        plane = _numbers(np.ravel(data[key]), path, key, 4)
    else:
        _check_file(path)
        try:  # the denorm text format: its reader's messages name the file and the values
            plane = load_denorm(path, normalize=False)
        except ValueError as e:
            raise CalibrationError(str(e)) from None
    try:
        return np.asarray(normalize_plane(plane, field=f'{path}: denorm'), np.float64)
    except ValueError as e:
        raise CalibrationError(str(e)) from None

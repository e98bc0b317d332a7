"""mmdet3d's numba kernels of the KITTI evaluation, compiled once per machine.

mmdet3d jits ``get_thresholds``, ``image_box_overlap``, ``compute_statistics_jit`` and
``fused_compute_statistics`` without ``cache=True``, so every process compiles them
again: about 10 s on a 2-core CPU, and the main job evaluates in three processes
(validation during training, the test and the flip-TTA test).  :func:`kernels` jits
the same Python functions with ``cache=True``: numba keeps their machine code in its
cache (``NUMBA_CACHE_DIR``, else ``__pycache__`` beside mmdet3d's source) and later
processes load it.  The code is mmdet3d's, so the results are the same; where a
function cannot be re-jitted (another numba or mmdet3d version) mmdet3d's own is used.
"""
from __future__ import annotations

import functools
import types
import warnings
from types import SimpleNamespace

__all__ = ['kernels']

_NAMES = ('get_thresholds', 'image_box_overlap', 'compute_statistics_jit',
          'fused_compute_statistics')


@functools.lru_cache(maxsize=None)
def kernels() -> SimpleNamespace:
    """The four kernels (attributes named as in mmdet3d), jitted with ``cache=True``.

    Each is a copy of mmdet3d's Python function with its own globals (mmdet3d's module
    is not changed), in which ``fused_compute_statistics`` finds the cached
    ``compute_statistics_jit``.
    """
    import numba
    from mmdet3d.evaluation.functional.kitti_utils import eval as kitti_eval
    env = dict(vars(kitti_eval))  # the functions' globals, ours
    out = {}
    for name in _NAMES:  # the callee before its caller
        orig = getattr(kitti_eval, name)
        py = getattr(orig, 'py_func', None)
        try:
            fn = types.FunctionType(py.__code__, env, py.__name__, py.__defaults__,
                                    py.__closure__)
            fn.__qualname__, fn.__module__ = py.__qualname__, py.__module__
            # mmdet3d: plain numba.jit for get_thresholds, nopython for the others
            jitted = numba.jit(cache=True)(fn) if name == 'get_thresholds' else \
                numba.jit(nopython=True, cache=True)(fn)
        except Exception as err:  # noqa: BLE001 - keep mmdet3d's own
            warnings.warn(f'monogae.evaluation.numba_kernels: {name} not re-jitted ({err})')
            jitted = orig
        env[name] = out[name] = jitted
    return SimpleNamespace(**out)

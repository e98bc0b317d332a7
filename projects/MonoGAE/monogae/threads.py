"""One BLAS thread for the small-array geometry of the data pipeline.

The pipeline's geometry (the Delaunay point location of the ground maps, plane fits)
calls LAPACK on tiny matrices: ``scipy.spatial.Delaunay.find_simplex`` solves one 2x2
system per triangle, a few thousand per camera ground map.  numpy and scipy each bundle
their own OpenBLAS, threaded by default with one thread per core.  Beside a training
step's own threads (torch's OpenMP pool, which waits actively for a while after each
parallel region, unless ``OMP_WAIT_POLICY=PASSIVE``) or another process on the same
cores, a threaded OpenBLAS call on
such matrices can stall for seconds: measured on a 2-core host beside a training
run, the barycentric transforms of 40 camera ground maps took 1.0-3.0 s in all (the
slowest map 0.4-1.8 s, in a run of a single map up to 12 s) with the default two
OpenBLAS threads, and 0.15-0.17 s (at most 6 ms a map) with one; the results are the
same (docs/learning.md, twenty-third session).

:func:`single_thread_blas` limits every loaded BLAS library to one thread for the
duration of a block (``threadpoolctl``) and restores the previous limits afterwards;
the OpenMP pool of torch is not touched.  The controller that finds the libraries is
made once, at the first block (the libraries of numpy and scipy are loaded by then:
``monogae.ground`` imports scipy); a block costs about 0.03 ms.  It is a context
manager and, called, a decorator (``@single_thread_blas()``): the ground maps'
:func:`~monogae.ground.refined_ground_map` and
:func:`~monogae.ground.ground_triangles` carry it, and
``RoadsideMono3DDataset.prepare_data`` runs its whole pipeline in a block.

:func:`set_blas_limit` turns the limit off (and on again) for the whole process: a
block then leaves the libraries' thread counts as they are (``tools/benchmark_pipeline.py``
compares both).

The limits are a library's, not a thread's.  The pipeline runs in the main thread of
its process (the training process, or a data-loader worker); an OpenBLAS whose thread
count another thread has set may ignore a limit set from a second thread.
"""
from __future__ import annotations

import contextlib
import threading
from typing import Iterator

__all__ = ['single_thread_blas', 'set_blas_limit', 'blas_limit_enabled']

_controller = None
_lock = threading.Lock()
_active = 0  # blocks open in this process (the limits are per library, not per thread)
_limiter = None
_enabled = True


def set_blas_limit(enabled: bool) -> bool:
    """Turn :func:`single_thread_blas`'s limit on or off for this process; returns the
    previous setting.  Blocks opened while it is off limit nothing (also after it is
    turned on again)."""
    global _enabled
    with _lock:
        previous, _enabled = _enabled, bool(enabled)
    return previous


def blas_limit_enabled() -> bool:
    """Whether :func:`single_thread_blas` limits the BLAS libraries (the default)."""
    return _enabled


def _get_controller():
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController
        _controller = ThreadpoolController()
    return _controller


@contextlib.contextmanager
def single_thread_blas() -> Iterator[None]:
    """Run the block with every BLAS library (OpenBLAS, MKL, BLIS) at one thread.

    Blocks may nest and may be open in several threads at once: the first to open sets
    the limits, the last to close restores the previous ones.
    """
    global _active, _limiter
    with _lock:
        if _active == 0:
            _limiter = (_get_controller().limit(limits=1, user_api='blas') if _enabled
                        else None)
        _active += 1
    try:
        yield
    finally:
        with _lock:
            _active -= 1
            if _active == 0:
                limiter, _limiter = _limiter, None
                if limiter is not None:
                    limiter.restore_original_limits()

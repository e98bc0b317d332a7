"""monogae.threads.single_thread_blas and where the pipeline's geometry uses it."""
import threading

import numpy as np
import pytest
from scipy.spatial import Delaunay
from threadpoolctl import threadpool_info, threadpool_limits

import monogae.ground.ground_map as gm
from monogae.threads import blas_limit_enabled, set_blas_limit, single_thread_blas


def _blas_threads():
    return [i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas']


@pytest.fixture
def two_blas_threads():
    """Every BLAS library at two threads for the test (the default on a 2-core host),
    so that a missing limit shows; the previous limits restored afterwards.  A library
    started with one thread may stay at one (OpenBLAS does not grow past its start)."""
    with threadpool_limits(limits=2, user_api='blas'):
        before = _blas_threads()
        if max(before, default=1) < 2:  # e.g. OpenBLAS started with OMP_NUM_THREADS=1
            pytest.skip('no BLAS library that runs more than one thread')
        yield before


def test_limits_set_and_restored(two_blas_threads):
    with single_thread_blas():
        assert set(_blas_threads()) == {1}
        with single_thread_blas():  # nested: still one, and the outer block keeps it
            assert set(_blas_threads()) == {1}
        assert set(_blas_threads()) == {1}
    assert _blas_threads() == two_blas_threads


def test_the_limit_can_be_turned_off_and_on(two_blas_threads):
    assert blas_limit_enabled()
    assert set_blas_limit(False) is True
    try:
        assert not blas_limit_enabled()
        with single_thread_blas():  # off: the libraries keep their threads
            assert _blas_threads() == two_blas_threads
            set_blas_limit(True)  # turned on inside an open block: that block limits nothing
        assert _blas_threads() == two_blas_threads
        with single_thread_blas():
            assert set(_blas_threads()) == {1}
        assert _blas_threads() == two_blas_threads
    finally:
        set_blas_limit(True)


def test_restored_after_an_error(two_blas_threads):
    with pytest.raises(RuntimeError, match='inside'):
        with single_thread_blas():
            raise RuntimeError('inside')
    assert _blas_threads() == two_blas_threads
    with single_thread_blas():  # usable again
        assert set(_blas_threads()) == {1}
    assert _blas_threads() == two_blas_threads


def test_blocks_in_two_threads(two_blas_threads):
    """The limits are per library, not per thread: a block of another thread that closes
    first leaves them set; the last block to close restores them.  (The limits are set
    from the main thread here, where the data pipeline runs: an OpenBLAS whose thread
    count was set by one thread may ignore another's.)"""
    done = []

    def other():
        with single_thread_blas():
            pass
        done.append(True)

    with single_thread_blas():
        t = threading.Thread(target=other)
        t.start()
        t.join(10)
        assert done
        assert set(_blas_threads()) == {1}
    assert _blas_threads() == two_blas_threads


def test_ground_map_point_location_runs_single_threaded(two_blas_threads, monkeypatch):
    """The Delaunay triangulation and its point location (LAPACK per triangle) of the
    refined ground map run with one BLAS thread; the map is unchanged by the limit."""
    seen = []

    class Recording(Delaunay):
        def __init__(self, *args, **kwargs):
            seen.append(('delaunay', _blas_threads()))
            super().__init__(*args, **kwargs)

        def find_simplex(self, *args, **kwargs):
            seen.append(('find_simplex', _blas_threads()))
            return super().find_simplex(*args, **kwargs)

    cam = np.array([[400.0, 0, 240], [0, 400.0, 135], [0, 0, 1]])
    plane = np.array([0.0, -1.0, 0.05, 6.0]) / np.linalg.norm([0.0, -1.0, 0.05])
    rng = np.random.default_rng(0)
    x, z = rng.uniform(-15, 15, 300), rng.uniform(10, 80, 300)
    y = (6.0 + 0.05 * z) + rng.normal(0, 0.05, 300)  # near the plane
    pts = np.stack([x, y, z], 1)
    ref, ref_mask, _ = gm.refined_ground_map(cam, plane, pts, (270, 480), stride=16)
    monkeypatch.setattr(gm, 'Delaunay', Recording)
    out, mask, stats = gm.refined_ground_map(cam, plane, pts, (270, 480), stride=16)
    assert stats['refined_cells'] > 0
    assert [k for k, _ in seen] == ['delaunay', 'find_simplex']
    assert all(set(v) == {1} for _, v in seen), seen
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(mask, ref_mask)
    assert _blas_threads() == two_blas_threads

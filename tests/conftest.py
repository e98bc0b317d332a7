import os

import pytest

os.environ.setdefault('OMP_NUM_THREADS', '2')
# see tools/train.py: idle OpenMP threads must not spin
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')


def pytest_configure(config):
    config.addinivalue_line('markers', 'slow: long-running test (excluded from `make test`)')


@pytest.fixture(scope='module')
def one_thread():
    """One intra-op thread for tests dominated by small kernels: avoids OpenMP
    spin/wait contention when the 2 cores are shared (several times faster then).
    Use with ``pytestmark = pytest.mark.usefixtures('one_thread')``."""
    import torch
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)

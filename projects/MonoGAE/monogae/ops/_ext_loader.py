"""Build, cache and load the compiled CPU kernels of :mod:`monogae.ops`.

The kernel source (``csrc/msda_cpu.cpp``) has a plain C ABI and includes no torch
headers, so it compiles with the system C++ compiler in about a second and is
independent of the installed torch's ABI.  It is loaded with :mod:`ctypes`; ctypes
releases the GIL during a call, so :func:`parallel_for` runs disjoint index ranges on
a small thread pool (``torch.get_num_threads()`` workers) truly in parallel.

Cache: ``$MONOGAE_EXT_DIR`` if set, else ``$XDG_CACHE_HOME/monogae/ops`` (default
``~/.cache/monogae/ops``), else a temporary directory when that is not writable.  The
file name carries a hash of the source, the compiler flags, the compiler's version and
the CPU's feature flags, so a changed source, compiler or machine (``-march=native``)
gets its own build; builds are written to a temporary name and renamed atomically so
concurrent processes (pytest-xdist, dataloader workers) never load a half-written file.

Nothing here raises when the compiler is missing or the build fails: :func:`load_kernel`
returns ``None``, logs one warning with the compiler's message and
:func:`kernel_error` returns it; callers then fall back to mmcv's PyTorch fallback.
Set ``MONOGAE_DISABLE_EXT=1`` to skip the compiled kernel altogether.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, List, Optional, Sequence

import torch

logger = logging.getLogger(__name__)

_SRC = Path(__file__).with_name('csrc') / 'msda_cpu.cpp'
_ABI_VERSION = 3
_BASE_FLAGS = ['-O3', '-std=c++17', '-shared', '-fPIC', '-fno-math-errno',
               # keep a*b+c as two roundings, like ATen's vectorised grid_sample
               '-ffp-contract=off']
_ARCH_FLAGS = ['-march=native']
# the *_omp entry points take their threads from torch's own OpenMP runtime (see
# csrc/msda_cpu.cpp); run_kernel uses them only with MONOGAE_MSDA_OPENMP=1
_OMP_FLAGS = ['-fopenmp']

_lock = threading.Lock()
_lib: Optional[ctypes.CDLL] = None
_tried = False
_error: Optional[str] = None
_lib_path: Optional[Path] = None
_load_pid = -1  # process that loaded the kernel (its OpenMP team is usable there only)


def _cache_dir() -> Path:
    env = os.environ.get('MONOGAE_EXT_DIR')
    if env:
        return Path(env)
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'monogae' / 'ops'


def _compiler() -> Optional[str]:
    for name in (os.environ.get('CXX'), 'c++', 'g++', 'clang++'):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpu_signature() -> str:
    """Machine + CPU feature flags (the build uses ``-march=native``)."""
    sig = platform.machine()
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith(('flags', 'Features', 'model name')):
                    sig += '|' + line.strip()
    except OSError:
        sig += '|' + platform.processor()
    return sig


def _compiler_version(cxx: str) -> str:
    try:
        return subprocess.run([cxx, '--version'], capture_output=True, text=True,
                              timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return ''


def _compile(cxx: str, out: Path, flags: List[str]) -> Optional[str]:
    """Compile to a temporary file next to ``out`` and rename; returns an error or None."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.stem + '.', suffix='.tmp.so', dir=out.parent)
    os.close(fd)
    cmd = [cxx, *flags, str(_SRC), '-o', tmp]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.SubprocessError) as exc:
        os.unlink(tmp)
        return f'{" ".join(cmd)}: {exc}'
    if res.returncode != 0:
        os.unlink(tmp)
        return f'{" ".join(cmd)} exited {res.returncode}: {res.stderr.strip()[-2000:]}'
    os.replace(tmp, out)
    return None


def _bind(lib: ctypes.CDLL) -> None:
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    for sfx in ('f32', 'f64'):
        fwd = getattr(lib, f'monogae_msda_forward_{sfx}')
        fwd.argtypes = [ptr] * 6 + [i64] * 10
        fwd.restype = None
        bwd = getattr(lib, f'monogae_msda_backward_{sfx}')
        bwd.argtypes = [ptr] * 9 + [i64] * 10
        bwd.restype = None
    lib.monogae_msda_abi_version.restype = ctypes.c_int
    if lib.monogae_msda_abi_version() != _ABI_VERSION:
        raise OSError('kernel ABI version mismatch')
    lib.monogae_msda_openmp.restype = ctypes.c_int
    if lib.monogae_msda_openmp():
        for sfx in ('f32', 'f64'):
            getattr(lib, f'monogae_msda_forward_omp_{sfx}').argtypes = [ptr] * 6 + [i64] * 9
            getattr(lib, f'monogae_msda_forward_omp_{sfx}').restype = None
            getattr(lib, f'monogae_msda_backward_omp_{sfx}').argtypes = [ptr] * 9 + [i64] * 9
            getattr(lib, f'monogae_msda_backward_omp_{sfx}').restype = None


def _try_load(path: Path) -> Optional[ctypes.CDLL]:
    try:
        lib = ctypes.CDLL(str(path))
        _bind(lib)
        return lib
    except (OSError, AttributeError) as exc:
        logger.debug('could not load %s: %s', path, exc)
        return None


def _build_and_load() -> Optional[ctypes.CDLL]:
    global _error, _lib_path
    if os.environ.get('MONOGAE_DISABLE_EXT', '0') not in ('', '0'):
        _error = 'disabled by MONOGAE_DISABLE_EXT'
        return None
    if not _SRC.is_file():
        _error = f'kernel source missing: {_SRC}'
        return None
    cxx = _compiler()
    if cxx is None:
        _error = 'no C++ compiler found (tried $CXX, c++, g++, clang++)'
        return None
    src = _SRC.read_bytes()
    cxx_version = _compiler_version(cxx)
    errors = []
    for flags in (_BASE_FLAGS + _OMP_FLAGS + _ARCH_FLAGS, _BASE_FLAGS + _ARCH_FLAGS,
                  _BASE_FLAGS):
        key = hashlib.sha256(b'\0'.join([
            src, ' '.join(flags).encode(), cxx.encode(), cxx_version.encode(),
            _cpu_signature().encode(), str(_ABI_VERSION).encode()])).hexdigest()[:16]
        for cache in (_cache_dir(), Path(tempfile.gettempdir()) / 'monogae_ops'):
            path = cache / f'msda_cpu_{key}.so'
            if path.is_file():
                lib = _try_load(path)
                if lib is not None:
                    _lib_path = path
                    return lib
            try:
                err = _compile(cxx, path, flags)
            except OSError as exc:  # cache directory not writable: try the next one
                errors.append(f'{cache}: {exc}')
                continue
            if err is not None:
                errors.append(err)
                break  # same flags fail in any directory; try the next flag set
            lib = _try_load(path)
            if lib is not None:
                _lib_path = path
                return lib
            errors.append(f'built {path} but could not load it')
    _error = '; '.join(errors) or 'unknown build failure'
    return None


def load_kernel() -> Optional[ctypes.CDLL]:
    """The compiled kernel library (built on first use), or None if unavailable."""
    global _lib, _tried, _load_pid
    if _tried:
        return _lib
    with _lock:
        if not _tried:
            _lib = _build_and_load()
            _load_pid = os.getpid()
            _tried = True
            if _lib is None:
                logger.warning('monogae.ops: compiled CPU deformable-attention kernel '
                               'unavailable, using mmcv\'s PyTorch fallback (%s)', _error)
    return _lib


def kernel_error() -> Optional[str]:
    """Why :func:`load_kernel` returned None (None when it loaded or was not tried)."""
    return _error


def kernel_path() -> Optional[Path]:
    """Path of the loaded shared library, if any."""
    return _lib_path


# ---------------------------------------------------------------------------
# parallel execution of [begin, end) ranges on a thread pool
_pool: Optional[ThreadPoolExecutor] = None
_pool_size = 0
_pool_pid = -1


def _get_pool(n: int) -> ThreadPoolExecutor:
    """Pool of n workers, re-created after a fork (a forked child inherits the pool
    object but not its threads, so reusing it would deadlock)."""
    global _pool, _pool_size, _pool_pid
    with _lock:
        if _pool is None or _pool_size != n or _pool_pid != os.getpid():
            if _pool is not None and _pool_pid == os.getpid():
                _pool.shutdown(wait=True)
            _pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix='monogae-msda')
            _pool_size = n
            _pool_pid = os.getpid()
        return _pool


def split_range(total: int, parts: int) -> List[Sequence[int]]:
    """Split ``[0, total)`` into at most ``parts`` contiguous, near-equal ranges."""
    parts = max(1, min(parts, total))
    bounds = [total * i // parts for i in range(parts + 1)]
    return [(bounds[i], bounds[i + 1]) for i in range(parts) if bounds[i + 1] > bounds[i]]


def parallel_for(fn: Callable[[int, int], None], total: int,
                 num_threads: Optional[int] = None) -> None:
    """Call ``fn(begin, end)`` on disjoint ranges covering ``[0, total)`` in parallel.

    ``num_threads`` defaults to ``torch.get_num_threads()``; ranges are run on the
    calling thread when only one is needed.  Exceptions propagate.
    """
    if total <= 0:
        return
    n = num_threads or torch.get_num_threads()
    ranges = split_range(total, n)
    if len(ranges) == 1:
        fn(*ranges[0])
        return
    pool = _get_pool(n)
    futures = [pool.submit(fn, b, e) for b, e in ranges[1:]]
    fn(*ranges[0])
    for f in futures:
        f.result()


def kernel_uses_openmp(lib: Optional[ctypes.CDLL] = None) -> bool:
    """Whether the loaded kernel was built with OpenMP (threads from torch's team)."""
    lib = lib if lib is not None else load_kernel()
    return bool(lib is not None and lib.monogae_msda_openmp())


def loaded_openmp_runtimes() -> List[str]:
    """Paths of the OpenMP runtimes mapped into this process (Linux; else [])."""
    try:
        with open('/proc/self/maps') as f:
            paths = {line.split()[-1] for line in f if 'libgomp' in line or 'libomp' in line
                     or 'libiomp' in line}
    except OSError:
        return []
    return sorted(p for p in paths if p.startswith('/'))


def run_kernel(lib: ctypes.CDLL, name: str, sfx: str, args: Sequence, total: int) -> None:
    """Run kernel ``name`` (``forward``/``backward``) of dtype ``sfx`` over ``[0, total)``.

    By default the range entry point on :func:`parallel_for`'s thread pool. With
    ``MONOGAE_MSDA_OPENMP=1`` and an OpenMP build, one call into
    ``monogae_msda_{name}_omp_{sfx}`` instead: the ranges run on torch's OpenMP team
    (``torch.get_num_threads()`` threads, as for any ATen op); never in a process
    forked after the kernel was loaded (GNU OpenMP hangs in a child whose parent had a
    thread team). Measured with the tools' ``OMP_WAIT_POLICY=PASSIVE`` (2 threads,
    docs/performance.md): the pool was 3-10 % faster, so it stays the default; the
    OpenMP path wins only with ``OMP_WAIT_POLICY=ACTIVE`` on an otherwise idle machine.
    """
    if total <= 0:
        return
    if kernel_uses_openmp(lib) and os.getpid() == _load_pid and \
            os.environ.get('MONOGAE_MSDA_OPENMP', '0') in ('1', 'true', 'yes'):
        getattr(lib, f'monogae_msda_{name}_omp_{sfx}')(*args, total)
        return
    fn = getattr(lib, f'monogae_msda_{name}_{sfx}')
    parallel_for(lambda b, e: fn(*args, b, e), total)

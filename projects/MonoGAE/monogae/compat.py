"""Fixes for known breakages of the pinned OpenMMLab stack on current torch.

Imported first by ``monogae/__init__.py``; :func:`apply` is idempotent.

1. ``torch.load`` and mmengine 0.10.7 checkpoints (torch >= 2.6).
   torch 2.6 changed the default of ``torch.load`` to ``weights_only=True``; mmengine 0.10.7
   calls ``torch.load(filename, map_location=...)`` without the argument, so loading or
   resuming a checkpoint written by mmengine's runner fails: its ``message_hub`` holds
   ``HistoryBuffer`` objects and numpy arrays/scalars.  Instead of turning the safe loader
   off (``weights_only=False`` unpickles anything, i.e. runs arbitrary code from the file),
   the few classes such checkpoints contain are added to torch's allow-list with
   ``torch.serialization.add_safe_globals``.  A checkpoint that needs anything else still
   fails with torch's error naming the global; users who trust such a file can load it
   with ``torch.load(path, weights_only=False)`` and re-save it.

2. mmengine's ``pytorch`` launcher on machines without CUDA.
   ``mmengine.dist.utils._init_dist_pytorch`` always calls ``torch.cuda.set_device``,
   which raises on a CPU build of torch.  Without CUDA the process group is initialised
   directly (gloo).  :func:`cpu_distributed_cfg` gives the matching runner settings (gloo
   backend, a DDP wrapper without ``device_ids`` that also synchronises BatchNorm, see
   ``monogae.engine.sync_bn``); ``tools/train.py`` and ``tools/test.py`` apply them when
   CUDA is absent.

3. The cost of mmengine's config text.
   A run of mmengine's runner formats the same config with yapf four times (its log,
   ``dump_config``, the visualiser's backend, ``RuntimeInfoHook``): 0.8 s each for the
   small config on a 2-core machine, 3.3 s of every ``tools/train.py`` and
   ``tools/test.py`` run.  yapf's ``FormatCode`` is a pure function of its text and
   style, so the name mmengine's config module calls is memoised
   (:func:`_memoised_format_code`, keyed by both); the text written and logged is the
   same.
"""
import _codecs
import pickle

import numpy as np
import torch

_APPLIED = False


def _numpy_globals():
    """Classes and functions numpy arrays, dtypes and scalars pickle through."""
    out = [np.ndarray, np.dtype]
    try:  # numpy < 2 keeps them in numpy.core, numpy >= 2 in numpy._core
        from numpy.core import multiarray
    except ImportError:  # pragma: no cover
        from numpy._core import multiarray
    out += [multiarray._reconstruct, multiarray.scalar]
    dtypes = getattr(np, 'dtypes', None)
    if dtypes is not None:  # numpy >= 1.25: one dtype class per scalar type
        out += [getattr(dtypes, n) for n in dir(dtypes) if n.endswith('DType')]
    return out


def _history_buffer_getattr(obj, name):
    """A ``getattr`` restricted to what ``HistoryBuffer`` pickles.

    ``HistoryBuffer._statistics_methods`` maps names to its own methods, which pickle as
    ``getattr(HistoryBuffer, 'mean')``.  Allowing the real ``builtins.getattr`` would let
    a file walk attributes of every allowed class; this stand-in only resolves methods of
    ``HistoryBuffer`` itself.
    """
    from mmengine.logging.history_buffer import HistoryBuffer
    if obj is HistoryBuffer and isinstance(name, str) and not name.startswith('_') \
            and callable(getattr(HistoryBuffer, name, None)):
        return getattr(HistoryBuffer, name)
    raise pickle.UnpicklingError(
        f'checkpoint asks for getattr({obj!r}, {name!r}), which the safe loader of '
        'monogae.compat does not allow')


def checkpoint_safe_globals():
    """The allow-list: everything an mmengine runner checkpoint pickles besides tensors."""
    from collections import Counter

    from mmengine.config import ConfigDict
    from mmengine.logging.history_buffer import HistoryBuffer
    return [HistoryBuffer, ConfigDict, Counter, (_codecs.encode, '_codecs.encode'),
            (_history_buffer_getattr, 'builtins.getattr'),
            (_history_buffer_getattr, '__builtin__.getattr')] + _numpy_globals()


def _patch_cpu_dist_init():
    import mmengine.dist.utils as dist_utils
    original = dist_utils._init_dist_pytorch
    if getattr(original, '_monogae_cpu', False):
        return

    def _init_dist_pytorch(backend, init_backend='torch', **kwargs):
        if torch.cuda.is_available() or init_backend != 'torch':
            return original(backend, init_backend=init_backend, **kwargs)
        import torch.distributed as torch_dist
        if backend == 'nccl':
            backend = 'gloo'
        torch_dist.init_process_group(backend=backend, **kwargs)

    _init_dist_pytorch._monogae_cpu = True
    dist_utils._init_dist_pytorch = _init_dist_pytorch


def cpu_distributed_cfg(cfg):
    """Adapt a runner config in place for distributed training without CUDA."""
    if torch.cuda.is_available() or cfg.get('launcher', 'none') == 'none':
        return cfg
    env_cfg = cfg.setdefault('env_cfg', {})
    dist_cfg = env_cfg.setdefault('dist_cfg', {})
    dist_cfg['backend'] = 'gloo'
    # BatchNorm statistics over the whole distributed batch (monogae.engine.sync_bn;
    # torch's SyncBatchNorm is CUDA-only) unless the config says cpu_sync_bn=False
    default = 'CPUSyncBNDistributedDataParallel' if cfg.get('cpu_sync_bn', True) else \
        'MMDistributedDataParallel'
    wrapper = cfg.get('model_wrapper_cfg', None) or dict(type=default)
    wrapper['device_ids'] = None
    wrapper.setdefault('find_unused_parameters', cfg.get('find_unused_parameters', False))
    cfg.model_wrapper_cfg = wrapper
    return cfg


_FORMAT_CACHE_SIZE = 8


def _memoised_format_code(format_code):
    """``format_code`` (yapf's ``FormatCode(text, style_config=...)``) with its last
    results kept, keyed by the text, the style and any other argument."""
    cache = {}

    def wrapped(unformatted_source, *args, **kwargs):
        try:
            key = (unformatted_source, repr(args), repr(sorted(kwargs.items())))
        except Exception:  # pragma: no cover  (an unprintable argument: no caching)
            return format_code(unformatted_source, *args, **kwargs)
        if key not in cache:
            if len(cache) >= _FORMAT_CACHE_SIZE:
                cache.pop(next(iter(cache)))
            cache[key] = format_code(unformatted_source, *args, **kwargs)
        return cache[key]

    wrapped.__wrapped__ = format_code
    wrapped.cache = cache
    return wrapped


def _patch_config_formatting():
    from mmengine.config import config as mm_config
    fc = getattr(mm_config, 'FormatCode', None)
    if fc is not None and not hasattr(fc, 'cache'):
        mm_config.FormatCode = _memoised_format_code(fc)


def apply():
    """Apply every fix (idempotent)."""
    global _APPLIED
    if _APPLIED:
        return
    add = getattr(torch.serialization, 'add_safe_globals', None)
    if add is not None:  # torch >= 2.4
        add(checkpoint_safe_globals())
    _patch_cpu_dist_init()
    _patch_config_formatting()
    _APPLIED = True


apply()

"""Training-loop reliability: atomic checkpoint writes, exact resume, hooks.

See docs/reliability.md for what each piece guarantees and how it is tested.
"""
from .atomic_io import atomic_local_backend_writes, atomic_write_bytes
from .hooks import (DistLossMeanHook, FreezeBNHook, NonFiniteLossHook, PreciseBNHook,
                    ProgressiveResizeHook, RNGStateHook, get_rng_state, set_rng_state, update_bn_stats)
from .loops import (EpochSampler, ReliableDataset, ReliableEpochBasedTrainLoop, SeededIndex,
                    request_stop, sample_seed, seeded_rng, stop_on_signals)
from .loss_balance import loss_family, loss_gradient_norms
from .memory import MemoryMonitorHook, process_memory_kib
from .optim import SkipNonFiniteOptimWrapper
from .sync_bn import CPUSyncBatchNorm, CPUSyncBNDistributedDataParallel, convert_cpu_sync_bn
from .runtime import (check_checkpoint, find_resumable_checkpoint, load_run_config,
                      reliable_train_cfg, remove_stale_temp_files)
from . import testing  # noqa: F401  (registers SelfKillHook for the crash tests)

__all__ = [
    'FreezeBNHook', 'NonFiniteLossHook', 'PreciseBNHook', 'ProgressiveResizeHook',
    'update_bn_stats', 'loss_family', 'loss_gradient_norms',
    'RNGStateHook', 'DistLossMeanHook', 'get_rng_state',
    'set_rng_state', 'atomic_local_backend_writes', 'atomic_write_bytes',
    'ReliableEpochBasedTrainLoop', 'ReliableDataset', 'EpochSampler', 'SeededIndex',
    'sample_seed', 'seeded_rng', 'request_stop', 'stop_on_signals', 'reliable_train_cfg',
    'check_checkpoint',
    'find_resumable_checkpoint', 'load_run_config', 'remove_stale_temp_files', 'MemoryMonitorHook',
    'process_memory_kib', 'CPUSyncBatchNorm', 'CPUSyncBNDistributedDataParallel',
    'convert_cpu_sync_bn', 'SkipNonFiniteOptimWrapper'
]

"""Hooks of the training loop."""
import math
import zlib

import torch
from mmengine.hooks import Hook
from mmdet3d.registry import HOOKS


@HOOKS.register_module()
class NonFiniteLossHook(Hook):
    """Stop training at the first NaN or infinite loss term, naming it.

    Runs right after each training iteration with the highest priority, i.e. before the
    checkpoint hook of the same iteration or epoch, so no checkpoint with weights
    updated from a non-finite loss is ever written; the last checkpoint stays the last
    good one.  Raises ``FloatingPointError`` with the iteration, the epoch and every
    non-finite term of the loss dictionary.

    Args:
        interval (int): check every ``interval`` iterations (1: every iteration; the
            check itself is a few scalar comparisons).
    """
    priority = 'VERY_HIGH'

    def __init__(self, interval=1):
        self.interval = interval

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        if outputs is None or not self.every_n_train_iters(runner, self.interval):
            return
        bad = {}
        for name, value in outputs.items():
            v = value.detach().float() if torch.is_tensor(value) else value
            try:
                finite = bool(torch.isfinite(v).all()) if torch.is_tensor(v) \
                    else math.isfinite(float(v))
            except (TypeError, ValueError):
                continue
            if not finite:
                bad[name] = v.tolist() if torch.is_tensor(v) else v
        if bad:
            terms = ', '.join(f'{k}={v}' for k, v in bad.items())
            msg = (f'non-finite loss at iteration {runner.iter + 1} (epoch '
                   f'{runner.epoch + 1}): {terms}; training stopped before any checkpoint '
                   'of these weights was written')
            runner.logger.error(msg)
            raise FloatingPointError(msg)


def get_rng_state() -> dict:
    """The global RNG states of Python, NumPy and torch (CPU and, if present, CUDA)."""
    import random

    import numpy as np
    state = dict(python=random.getstate(), numpy=np.random.get_state(legacy=False),
                 torch=torch.get_rng_state())
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state['cuda'] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore what :func:`get_rng_state` returned (CUDA only when it is present)."""
    import random

    import numpy as np
    random.setstate(_as_tuples(state['python']))
    np.random.set_state(state['numpy'])
    torch.set_rng_state(state['torch'].cpu())
    if 'cuda' in state and torch.cuda.is_available() \
            and len(state['cuda']) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in state['cuda']])


def _as_tuples(x):
    """``random.setstate`` needs tuples; a checkpoint round trip may give lists."""
    return tuple(_as_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


@HOOKS.register_module()
class RNGStateHook(Hook):
    """Save the global RNG states in every checkpoint and restore them on resume.

    mmengine checkpoints hold weights, optimizer, schedulers and the message hub but not
    the random generators, so a resumed run draws other random numbers (dropout,
    anything random in the model) than the uninterrupted one.  The states are stored as
    ``checkpoint['rng_state']`` (plain tuples, ndarrays and tensors: loadable with
    ``torch.load(weights_only=True)`` through :mod:`monogae.compat`) and put back right
    before training starts when the run *resumes* (not for ``load_from`` fine-tuning).
    Validation runs are made RNG-neutral (states saved before, restored after), so a
    checkpoint written at the end of an epoch resumes like the uninterrupted run, which
    validates after writing it.

    In distributed runs the checkpoint (written by rank 0) holds rank 0's states, which
    every rank gets back; with mmengine's default ``diff_rank_seed=False`` all ranks
    start from the same seed and draw alike, so this is what they had.
    """
    priority = 'NORMAL'

    def __init__(self):
        self._pending = None
        self._val_state = None

    def before_save_checkpoint(self, runner, checkpoint):
        checkpoint['rng_state'] = get_rng_state()

    def after_load_checkpoint(self, runner, checkpoint):
        self._pending = checkpoint.get('rng_state')

    def before_train(self, runner):
        if self._pending is not None and getattr(runner, '_resume', False):
            set_rng_state(self._pending)
            runner.logger.info('restored the random generators of the checkpoint')
        self._pending = None

    def before_val(self, runner):
        self._val_state = get_rng_state()

    def after_val(self, runner):
        if self._val_state is not None:
            set_rng_state(self._val_state)
            self._val_state = None


@HOOKS.register_module()
class DistLossMeanHook(Hook):
    """Log the mean of every loss term over all processes (distributed training).

    mmengine logs the loss dictionary of rank 0 only, i.e. of its part of the batch.
    This hook all-reduces the scalar outputs of each training iteration (mean over the
    processes) in place, before ``RuntimeInfoHook`` logs them and before
    :class:`NonFiniteLossHook` checks them: the logged loss is the loss of the whole
    batch (N processes x batch B logs like 1 process x batch N*B), and a NaN on any
    process stops every process at the same iteration (no process is left waiting
    for the others in the next collective).  Gradients are not touched (DDP averages
    them already).  Costs two small all-reduces per iteration; a no-op without
    distributed training.
    """
    priority = 'HIGHEST'

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        from mmengine.dist import get_world_size, is_distributed
        if not outputs or not is_distributed() or get_world_size() < 2:
            return
        import torch.distributed as torch_dist
        keys = [k for k, v in outputs.items() if torch.is_tensor(v) and v.numel() == 1]
        if not keys:
            return
        ref = outputs[keys[0]]
        # all processes must reduce the same terms: compare a code of the key list
        code = float(zlib.crc32('\n'.join(keys).encode()))
        check = torch.tensor([code, -code], dtype=torch.float64, device=ref.device)
        torch_dist.all_reduce(check, op=torch_dist.ReduceOp.MAX)
        if check[0].item() != -check[1].item():
            runner.logger.warning('loss terms differ between processes at iteration '
                                  f'{runner.iter + 1}: logging rank {runner.rank} only')
            return
        vals = torch.stack([outputs[k].detach().float().reshape(()).to(ref.device)
                            for k in keys])
        torch_dist.all_reduce(vals)
        vals /= get_world_size()
        for k, v in zip(keys, vals):
            outputs[k] = v.to(outputs[k].dtype)


def _find_pipeline(dataset):
    """The ``Compose`` of ``dataset`` or of the dataset it wraps (``.dataset``)."""
    seen = 0
    while dataset is not None and seen < 8:
        if getattr(dataset, 'pipeline', None) is not None:
            return dataset.pipeline
        dataset, seen = getattr(dataset, 'dataset', None), seen + 1
    raise AttributeError('ProgressiveResizeHook: the training dataset has no pipeline')


@HOOKS.register_module()
class ProgressiveResizeHook(Hook):
    """Train the first epochs at a smaller input (progressive resizing).

    Before each training epoch, sets the ``scale`` of every ``resize_type`` step of the
    training pipeline: ``scales[k]`` from epoch ``round(switch_at[k] * max_epochs)`` on
    (``switch_at[0]`` is 0; the last scale is the config's own input size, the one of
    the test pipeline).  Every camera parameter follows the resize (``ResizeMono3D``
    scales ``cam2img``), so the geometry stays exact at each scale.  The scale depends
    only on the epoch, so a resumed run continues at the right one.  With persistent
    data-loader workers, the workers are restarted when the scale changes (they hold a
    copy of the pipeline), as mmdet's ``PipelineSwitchHook`` does.

    Args:
        scales: (W, H) per phase, smallest first.
        switch_at: fraction of ``max_epochs`` at which each phase starts (increasing,
            first 0).
        resize_type: the class name of the resize step.
    """
    priority = 'NORMAL'

    def __init__(self, scales, switch_at, resize_type='ResizeMono3D'):
        scales = [tuple(int(v) for v in s) for s in scales]
        switch_at = [float(f) for f in switch_at]
        if len(scales) != len(switch_at) or not scales:
            raise ValueError(f'ProgressiveResizeHook: scales ({len(scales)}) and switch_at '
                             f'({len(switch_at)}) must have the same non-zero length')
        if switch_at[0] != 0 or any(b <= a for a, b in zip(switch_at, switch_at[1:])) \
                or switch_at[-1] >= 1:
            raise ValueError(f'ProgressiveResizeHook: switch_at must start at 0 and increase '
                             f'below 1, got {switch_at}')
        if any(len(s) != 2 or min(s) <= 0 for s in scales):
            raise ValueError(f'ProgressiveResizeHook: scales must be positive (W, H), '
                             f'got {scales}')
        self.scales, self.switch_at, self.resize_type = scales, switch_at, resize_type
        self._current = None

    def scale_at(self, epoch: int, max_epochs: int):
        """The (W, H) of ``epoch`` (0-based) in a run of ``max_epochs``."""
        k = 0
        for i, f in enumerate(self.switch_at):
            if epoch >= int(round(f * max_epochs)):
                k = i
        return self.scales[k]

    def before_train_epoch(self, runner):
        scale = self.scale_at(runner.epoch, runner.max_epochs)
        if scale == self._current:
            return
        loader = runner.train_dataloader
        steps = [t for t in _find_pipeline(loader.dataset).transforms
                 if type(t).__name__ == self.resize_type]
        if not steps:
            raise KeyError(f'ProgressiveResizeHook: no {self.resize_type} step in the '
                           'training pipeline')
        for t in steps:
            t.scale = scale
        if getattr(loader, 'persistent_workers', False) and \
                getattr(loader, '_iterator', None) is not None:
            # the workers hold copies of the pipeline: start new ones
            loader._iterator = None
        runner.logger.info(f'ProgressiveResizeHook: epoch {runner.epoch + 1}: training '
                           f'input {scale[0]}x{scale[1]}')
        self._current = scale


def _bn_layers(model):
    return [m for m in model.modules()
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


def update_bn_stats(model, batches, num_batches: int) -> int:
    """Recompute the BatchNorm running statistics of ``model`` (precise BN).

    Runs ``model.test_step`` on up to ``num_batches`` items of ``batches`` (mmengine data
    batches) without gradients, every BatchNorm layer in training mode with
    ``momentum=None`` (the running mean / variance become the plain average over those
    batches instead of an exponential average dominated by the last few dozen steps
    and by weights that were still changing), every other module in eval mode.  In a
    distributed run the statistics are then averaged over the processes.

    Returns the number of batches used.  With none (an empty loader), or when the new
    statistics are not finite (a corrupt frame), the previous statistics are restored
    and 0 is returned; the caller logs it.  Layers that ``test_step`` does not reach
    (training-only branches) keep their statistics.
    """
    from mmengine.dist import all_reduce, get_world_size
    bns = _bn_layers(model)
    if not bns or num_batches <= 0:
        return 0
    saved = [(m.momentum, m.running_mean.clone(), m.running_var.clone(),
              m.num_batches_tracked.clone()) for m in bns]
    was_training = model.training
    model.eval()
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
        m.train()
    n, finite = 0, False
    try:
        with torch.no_grad():
            for data in batches:
                if n >= num_batches:
                    break
                model.test_step(data)
                n += 1
        if get_world_size() > 1:
            for m in bns:
                all_reduce(m.running_mean, op='mean')
                all_reduce(m.running_var, op='mean')
        finite = all(bool(torch.isfinite(m.running_mean).all() and
                          torch.isfinite(m.running_var).all()) for m in bns)
    finally:
        # also when a batch raised: the model leaves as it came, statistics included
        for m, (mom, mean, var, count) in zip(bns, saved):
            m.momentum = mom
            # all layers when nothing usable was seen; else the layers the test-time
            # forward does not reach (training-only branches) keep their statistics
            if n == 0 or not finite or int(m.num_batches_tracked) == 0:
                m.running_mean.copy_(mean)
                m.running_var.copy_(var)
                m.num_batches_tracked.copy_(count)
        model.train(was_training)
    return n if finite else 0


def _unwrapped_model(runner):
    """The runner's model without its DDP-style wrapper."""
    from mmengine.model import is_model_wrapper
    return runner.model.module if is_model_wrapper(runner.model) else runner.model


def _recompute_bn_stats(runner, num_samples: int, hook: str, kept: str) -> int:
    """:func:`update_bn_stats` of the runner's (unwrapped) model over ``num_samples``
    frames of its training loader (rounded up to whole batches of its ``batch_size``),
    logged as ``hook``'s: the layers and batches, or ``kept`` as a warning when nothing
    was usable."""
    model = _unwrapped_model(runner)
    loader = runner.train_dataloader
    per_batch = max(1, int(getattr(loader, 'batch_size', None) or 1))
    n = update_bn_stats(model, loader, -(-int(num_samples) // per_batch))
    if n == 0:
        runner.logger.warning(f'{hook}: epoch {runner.epoch + 1}: {kept}')
    else:
        runner.logger.info(f'{hook}: epoch {runner.epoch + 1}: BatchNorm statistics of '
                           f'{len(_bn_layers(model))} layers averaged over {n} batches')
    return n


@HOOKS.register_module()
class PreciseBNHook(Hook):
    """Recompute the BatchNorm statistics over training batches before they are used.

    With small batches (the small config trains with 2 frames per batch) the running
    statistics are an exponential average (``momentum`` 0.1: about the last 20 steps)
    of noisy per-batch statistics, taken while the weights were still moving; the
    network then runs at test time on statistics that none of its training batches
    had.  After a training epoch this hook replaces them with the average over
    ``num_samples`` training samples under the current weights (precise BN: Wu &
    Johnson, "Rethinking 'Batch' in BatchNorm", 2021; :func:`update_bn_stats`).  It
    runs with a priority above the checkpoint hook, so the checkpoint of the epoch holds
    the new statistics, and only on the epochs that are validated (``interval=None``:
    those of the training loop's ``val_interval``) and on the last one.  Training itself
    is unchanged (it normalises with batch statistics).

    Args:
        num_samples: training samples (frames) to average over (rounded up to whole
            batches of the training data loader).
        interval: run every ``interval`` epochs; ``None``: on the epochs the loop
            validates.
    """
    priority = 'ABOVE_NORMAL'

    def __init__(self, num_samples: int = 200, interval=None):
        if int(num_samples) <= 0:
            raise ValueError(f'PreciseBNHook: num_samples must be > 0, got {num_samples}')
        if interval is not None and int(interval) <= 0:
            raise ValueError(f'PreciseBNHook: interval must be > 0 or None, got {interval}')
        self.num_samples = int(num_samples)
        self.interval = None if interval is None else int(interval)

    def _due(self, runner) -> bool:
        if self.is_last_train_epoch(runner):
            return True
        interval = self.interval
        if interval is None:
            loop = runner.train_loop
            interval = getattr(loop, 'val_interval', None)
            if not interval or (runner.epoch + 1) < getattr(loop, 'val_begin', 1):
                return False
        return self.every_n_epochs(runner, interval)

    def after_train_epoch(self, runner):
        if not self._due(runner):
            return
        _recompute_bn_stats(runner, self.num_samples, 'PreciseBNHook',
                            'BatchNorm statistics kept (no training batch, or the new '
                            'statistics were not finite)')


@HOOKS.register_module()
class FreezeBNHook(Hook):
    """From a training epoch on, train with the BatchNorm statistics that the test uses.

    In training mode a BatchNorm layer normalises with the statistics of its batch (2
    frames in the small config: noisy, above all on the coarse levels), at test time
    with its running statistics: the network is tested on a normalisation it never
    trained with.  At the start of epoch ``begin_epoch`` (0-based, as
    ``runner.epoch``) this hook recomputes the running statistics over
    ``num_samples`` training frames under the current weights (precise BN,
    :func:`update_bn_stats`) and from then on keeps every BatchNorm layer in eval mode
    for the rest of training (re-applied before each iteration: the training loop
    puts the model back into training mode every epoch and after each validation).
    The affine weights still train.  Resumed after ``begin_epoch``, it freezes the
    checkpoint's statistics without recomputing them.

    Args:
        begin_epoch: the first epoch trained with frozen statistics (for the main job,
            the epoch of the learning-rate decay).
        num_samples: training frames for the statistics (whole batches).
    """
    priority = 'ABOVE_NORMAL'

    def __init__(self, begin_epoch: int, num_samples: int = 400):
        if int(begin_epoch) < 0:
            raise ValueError(f'FreezeBNHook: begin_epoch must be >= 0, got {begin_epoch}')
        if int(num_samples) <= 0:
            raise ValueError(f'FreezeBNHook: num_samples must be > 0, got {num_samples}')
        self.begin_epoch = int(begin_epoch)
        self.num_samples = int(num_samples)
        self._frozen_bns = None  # the BatchNorm layers kept in eval mode, once frozen

    def before_train_epoch(self, runner):
        if self._frozen_bns is not None or runner.epoch < self.begin_epoch:
            return
        model = _unwrapped_model(runner)
        if runner.epoch == self.begin_epoch:
            _recompute_bn_stats(runner, self.num_samples, 'FreezeBNHook',
                                'no usable training batch; the running BatchNorm '
                                'statistics are frozen as they are')
        runner.logger.info(f'FreezeBNHook: BatchNorm layers in eval mode from epoch '
                           f'{runner.epoch + 1} on')
        self._frozen_bns = _bn_layers(model)

    def before_train_iter(self, runner, batch_idx, data_batch=None):
        for m in self._frozen_bns or ():
            if m.training:
                m.eval()

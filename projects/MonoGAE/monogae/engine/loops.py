"""An epoch-based training loop that resumes exactly, seeds each sample and can skip
bad frames.

mmengine's ``EpochBasedTrainLoop`` restarts the interrupted epoch from its first
batch when it resumes from an iteration checkpoint (``CheckpointHook(by_epoch=False)``):
the batches already trained on are trained on again and the run ends
``iter % len(dataloader)`` iterations late.  Its data augmentation draws from the
global RNG of each data-loader worker, so a resumed run (fresh workers) augments the
remaining frames differently from an uninterrupted one, and so do runs with another
``num_workers``.  :class:`ReliableEpochBasedTrainLoop` fixes both:

* **Exact mid-epoch resume.**  A run resumed at iteration ``i`` of epoch ``e`` skips
  the ``i - e * len(dataloader)`` batches already consumed *without loading them*
  (the sampler's index list is cut, so the data order of the rest of the epoch is the
  one of the uninterrupted run), continues the batch index (logging) and ends after
  ``max_epochs * len(dataloader)`` iterations in total.
* **Per-sample seeding.**  Each frame's pipeline runs with Python's, NumPy's and
  torch's global RNGs seeded by ``(seed, epoch, dataset index)``
  (:func:`sample_seed`) and restored afterwards, so random augmentations are a pure
  function of the seed, the epoch and the frame: independent of ``num_workers``,
  ``persistent_workers``, the number of processes and of resuming.
* **Counted skip of bad frames** (``max_bad_frames > 0``): a frame whose loading or
  pipeline raises (missing/corrupt image, ...) is logged with the dataset's error
  (which names the file) and replaced by the next good frame; more than
  ``max_bad_frames`` failures (per process, over the whole run) stop training with an
  error naming the last one.  The default ``0`` raises at the first bad frame.
* **A checkpoint when training stops on an error** (``save_on_error``, default on):
  an exception (a missing image, an out-of-memory error, ``KeyboardInterrupt``,
  ``SystemExit`` from a SIGTERM handler) leaves ``iter_<N>.pth`` in the work dir with
  the weights, optimizer, schedulers and RNG state after the last finished step ``N``
  (and points ``last_checkpoint`` at it), so ``tools/train.py --resume`` goes on from
  there instead of from the last periodic checkpoint; the exception is re-raised.
  Nothing is written for a ``FloatingPointError`` (:class:`NonFiniteLossHook`: weights
  updated from a non-finite loss), for non-finite weights, before the first step, or
  when the periodic checkpoint of that iteration exists already.  An exception raised
  by a hook *after* a step's update (before the later hooks of that iteration ran)
  saves that step's weights with the iteration-based schedulers one step behind; a
  signal therefore does not stop the loop where it lands: :func:`stop_on_signals`
  (``tools/train.py``: SIGTERM) asks it to stop at the end of the running iteration,
  after all its hooks (a second signal stops at once).
* Creating the epoch's data-loader iterator does not consume the global torch RNG
  (torch draws the workers' base seed from it), so together with
  :class:`~monogae.engine.hooks.RNGStateHook` a resumed model sees the same random
  numbers (dropout) as in the uninterrupted run.

The data loader built by mmengine is rebuilt once around a thin
:class:`ReliableDataset` wrapper (same sampler, batch size, workers, collate and
worker-init functions); ``runner.train_dataloader.dataset`` is the wrapper, which
forwards every other attribute (``metainfo``, ``get_data_info``, ...) to the dataset.
"""
import contextlib
import gc
import multiprocessing
import os.path as osp
import random
from typing import Dict, List, Optional, Tuple, Union

import numpy as np
import torch
from mmengine.logging import print_log
from mmengine.runner import EpochBasedTrainLoop
from torch.utils.data import BatchSampler, DataLoader, Dataset
from mmdet3d.registry import LOOPS

__all__ = ['ReliableEpochBasedTrainLoop', 'ReliableDataset', 'SeededIndex', 'sample_seed',
           'seeded_rng', 'EpochSampler', 'request_stop', 'stop_on_signals']

_STOP = {'reason': None}  # set by request_stop(): the loop stops after its iteration


def request_stop(reason: Optional[str]) -> None:
    """Ask a running :class:`ReliableEpochBasedTrainLoop` to stop at the end of its
    current iteration (raising ``SystemExit(reason)`` there, which writes the checkpoint
    of that iteration with ``save_on_error``); ``None`` withdraws the request."""
    _STOP['reason'] = reason


def stop_on_signals(signals=None) -> None:
    """Install handlers (default: SIGTERM) that stop training at the end of the
    running iteration (:func:`request_stop`); a second signal raises ``SystemExit`` at
    once (e.g. while a validation runs)."""
    import signal as _signal
    signals = (_signal.SIGTERM,) if signals is None else tuple(signals)

    def handler(signum, frame):
        name = _signal.Signals(signum).name
        if _STOP['reason'] is not None:
            raise SystemExit(f'stopped by a second {name}')
        request_stop(f'stopped by {name}')
        print_log(f'{name}: training stops after the running iteration (its checkpoint '
                  'is written); send it again to stop at once', logger='current', level=30)
    for sig in signals:
        _signal.signal(sig, handler)


def sample_seed(seed: int, epoch: int, index: int) -> int:
    """The augmentation seed of dataset frame ``index`` in (0-based) ``epoch``.

    A 32-bit integer from ``numpy.random.SeedSequence([seed, epoch, index])``
    (well mixed: neighbouring frames or epochs get unrelated streams).
    """
    ss = np.random.SeedSequence([int(seed) % (1 << 32), int(epoch), int(index)])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


class SeededIndex(int):
    """A dataset index (an ``int``) that carries the seed of its frame's augmentation."""

    def __new__(cls, value: int, seed: int):
        obj = super().__new__(cls, value)
        obj.seed = int(seed)
        return obj

    def __reduce__(self):  # passes through the workers' index queues
        return (SeededIndex, (int(self), self.seed))

    def __repr__(self):
        return f'SeededIndex({int(self)}, seed={self.seed})'


@contextlib.contextmanager
def seeded_rng(seed: Optional[int]):
    """Run the block with ``random``, ``numpy.random`` and torch's CPU RNG seeded by
    ``seed``; the three previous states are restored afterwards (``None``: no-op)."""
    if seed is None:
        yield
        return
    py_state, np_state = random.getstate(), np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)


class EpochSampler:
    """Wraps a sampler: tags its indices with :func:`sample_seed` of ``epoch`` and drops
    the first ``skip`` of them once (the part of an epoch trained before a resume).

    ``set_epoch``/``__len__`` and every other attribute go to the wrapped sampler.
    """

    def __init__(self, sampler, seed: Optional[int] = None, epoch: int = 0, skip: int = 0):
        self.sampler = sampler
        self.seed = seed
        self.epoch = epoch
        self.skip = skip

    def __iter__(self):
        skip, self.skip = self.skip, 0
        seed, epoch = self.seed, self.epoch
        for k, idx in enumerate(self.sampler):
            if k < skip:
                continue
            yield idx if seed is None else SeededIndex(idx, sample_seed(seed, epoch, idx))

    def __len__(self):
        return len(self.sampler)

    def __getattr__(self, name):
        if name == 'sampler':
            raise AttributeError(name)
        return getattr(self.sampler, name)


class ReliableDataset(Dataset):
    """Dataset wrapper: per-sample seeded pipelines and counted skips of bad frames.

    Args:
        dataset: the wrapped dataset (any map-style dataset).
        max_bad_frames (int): frames that may fail (raise) before training stops; 0
            re-raises the first failure.  The count is shared by the data-loader
            workers of one process.
    """

    def __init__(self, dataset, max_bad_frames: int = 0):
        self.dataset = dataset
        self.max_bad_frames = int(max_bad_frames)
        if self.max_bad_frames < 0:
            raise ValueError(f'max_bad_frames must be >= 0, got {max_bad_frames}')
        # shared with fork- and spawn-started workers (inherited at worker start)
        self._bad = multiprocessing.get_context('spawn').Value('i', 0) \
            if self.max_bad_frames else None

    @property
    def num_bad_frames(self) -> int:
        """Frames skipped so far (all workers of this process)."""
        return 0 if self._bad is None else int(self._bad.value)

    def __len__(self):
        return len(self.dataset)

    def __getattr__(self, name):
        if name in ('dataset', '_bad', 'max_bad_frames') or name.startswith('__'):
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def _describe(self, idx: int) -> str:
        try:
            info = self.dataset.get_data_info(idx)
            name = info.get('frame_id', info.get('sample_idx', idx))
            return f'frame {name} ({info.get("img_path", "?")})'
        except Exception:  # noqa: BLE001 - only for the message
            return f'index {idx}'

    def __getitem__(self, idx):
        seed = getattr(idx, 'seed', None)
        idx = int(idx)
        n = len(self.dataset)
        for attempt in range(n):
            j = (idx + attempt) % n
            try:
                with seeded_rng(None if seed is None else
                                (seed if attempt == 0 else sample_seed(seed, 0, j))):
                    return self.dataset[j]
            except Exception as err:
                if self._bad is None:
                    raise
                with self._bad.get_lock():
                    self._bad.value += 1
                    count = self._bad.value
                where = self._describe(j)
                if count > self.max_bad_frames:
                    raise RuntimeError(
                        f'{count} bad frames, more than max_bad_frames='
                        f'{self.max_bad_frames}; the last one, {where}, failed with '
                        f'{type(err).__name__}: {err}') from err
                print_log(f'skipping bad {where} ({count}/{self.max_bad_frames} allowed): '
                          f'{type(err).__name__}: {err}', logger='current', level=30)
        raise RuntimeError(f'no frame of the {n} in the dataset could be loaded')


def _rebuild_dataloader(dl: DataLoader, dataset) -> DataLoader:
    """A DataLoader like ``dl`` (same sampler objects and settings) over ``dataset``."""
    kwargs = dict(num_workers=dl.num_workers, collate_fn=dl.collate_fn,
                  pin_memory=dl.pin_memory, timeout=dl.timeout,
                  worker_init_fn=dl.worker_init_fn, generator=dl.generator,
                  multiprocessing_context=dl.multiprocessing_context,
                  persistent_workers=dl.persistent_workers,
                  pin_memory_device=getattr(dl, 'pin_memory_device', ''))
    if dl.num_workers > 0:
        kwargs['prefetch_factor'] = dl.prefetch_factor
    if hasattr(dl, 'in_order'):
        kwargs['in_order'] = dl.in_order
    if dl.batch_size is not None and type(dl.batch_sampler) is BatchSampler:
        return DataLoader(dataset, batch_size=dl.batch_size, sampler=dl.sampler,
                          drop_last=dl.drop_last, **kwargs)
    return DataLoader(dataset, batch_sampler=dl.batch_sampler, **kwargs)


@LOOPS.register_module()
class ReliableEpochBasedTrainLoop(EpochBasedTrainLoop):
    """``EpochBasedTrainLoop`` with exact mid-epoch resume, per-sample seeding and
    counted skips of bad frames (module doc).

    Args:
        runner, dataloader, max_epochs, val_begin, val_interval, dynamic_intervals: as
            mmengine's ``EpochBasedTrainLoop``.
        seed_per_sample (bool): seed each frame's pipeline (default True).
        max_bad_frames (int): frames that may fail before training stops (default 0).
        val_at_end (bool): validate after the last epoch (default True; mmengine always
            does).  False: no validation after the last epoch, even at a multiple of
            ``val_interval``: the caller evaluates the final model (the main job tests
            the last checkpoint anyway, with pictures; validating it first would do the
            work twice).
    """

    def __init__(self, runner, dataloader: Union[DataLoader, Dict], max_epochs: int,
                 val_begin: int = 1, val_interval: int = 1,
                 dynamic_intervals: Optional[List[Tuple[int, int]]] = None,
                 seed_per_sample: bool = True, max_bad_frames: int = 0,
                 val_at_end: bool = True, save_on_error: bool = True) -> None:
        super().__init__(runner, dataloader, max_epochs, val_begin=val_begin,
                         val_interval=val_interval, dynamic_intervals=dynamic_intervals)
        self.val_at_end = bool(val_at_end)
        self.save_on_error = bool(save_on_error)
        self._stepped = False  # the running iteration's optimizer step is done
        self.seed_per_sample = seed_per_sample
        self.max_bad_frames = int(max_bad_frames)
        self.dataloader = _rebuild_dataloader(
            self.dataloader, ReliableDataset(self.dataloader.dataset, self.max_bad_frames))
        bs = self.dataloader.batch_sampler
        self._sampler = None
        if hasattr(bs, 'sampler'):
            self._sampler = EpochSampler(bs.sampler)
            bs.sampler = self._sampler
        self._reported_bad = 0
        self._gc_frozen = False

    def run(self) -> torch.nn.Module:
        """Train (mmengine's loop; after the last epoch a validation only with
        ``val_at_end``; a checkpoint of the last finished step if an exception stops
        it, with ``save_on_error``)."""
        self.runner.call_hook('before_train')
        try:
            while self._epoch < self._max_epochs and not self.stop_training:
                self.run_epoch()
                self._decide_current_val_interval()
                last = self._epoch == self._max_epochs
                due = self._epoch % self.val_interval == 0 or last
                if (self.runner.val_loop is not None and self._epoch >= self.val_begin
                        and due and (self.val_at_end or not last)):
                    self.runner.val_loop.run()
        except BaseException as err:
            if self.save_on_error:
                self._save_after_error(err)
            raise
        self.runner.call_hook('after_train')
        return self.runner.model

    def run_iter(self, idx, data_batch) -> None:
        """mmengine's iteration; records when its optimizer step has been taken (an
        exception in a hook after it leaves the weights of iteration ``iter + 1``)."""
        self.runner.call_hook('before_train_iter', batch_idx=idx, data_batch=data_batch)
        self._stepped = False
        outputs = self.runner.model.train_step(data_batch,
                                               optim_wrapper=self.runner.optim_wrapper)
        self._stepped = True
        self.runner.call_hook('after_train_iter', batch_idx=idx, data_batch=data_batch,
                              outputs=outputs)
        self._iter += 1
        self._stepped = False
        if _STOP['reason'] is not None:
            reason, _STOP['reason'] = _STOP['reason'], None
            raise SystemExit(reason)

    def _save_after_error(self, err: BaseException) -> Optional[str]:
        """Write ``iter_<N>.pth`` of the last finished step ``N`` after ``err`` stopped
        training (see the module doc for when nothing is written); returns its path.
        A failure to write is logged and does not hide ``err``."""
        from mmengine.dist import is_main_process
        runner = self.runner
        done = self._iter + int(self._stepped)
        what = f'{type(err).__name__}: {err}' if str(err) else type(err).__name__
        if isinstance(err, FloatingPointError) or done == 0 or not is_main_process():
            return None
        n = len(self.dataloader)
        names = [f'iter_{done}.pth'] + ([f'epoch_{done // n}.pth'] if n and done % n == 0
                                        else [])
        if any(osp.isfile(osp.join(runner.work_dir, nm)) for nm in names):
            print_log(f'training stopped at iteration {done} ({what}); its checkpoint '
                      f'exists already', logger='current', level=40)
            return None
        model = runner.model.module if hasattr(runner.model, 'module') else runner.model
        bad = [k for k, v in model.state_dict().items()
               if torch.is_tensor(v) and v.is_floating_point() and
               not bool(torch.isfinite(v).all())]
        if bad:
            print_log(f'training stopped at iteration {done} ({what}); no checkpoint '
                      f'written: non-finite weights ({", ".join(bad[:3])}'
                      f'{", ..." if len(bad) > 3 else ""})', logger='current', level=40)
            return None
        path = osp.join(runner.work_dir, names[0])
        try:
            runner.save_checkpoint(runner.work_dir, names[0], save_optimizer=True,
                                   save_param_scheduler=True,
                                   meta=dict(epoch=self._epoch, iter=done))
            from .atomic_io import atomic_write_bytes
            atomic_write_bytes(osp.join(runner.work_dir, 'last_checkpoint'),
                               path.encode('utf-8'))
        except Exception as save_err:  # noqa: BLE001 - reported, the original is raised
            print_log(f'training stopped at iteration {done} ({what}); writing its '
                      f'checkpoint {path} failed too: {type(save_err).__name__}: '
                      f'{save_err}', logger='current', level=40)
            return None
        print_log(f'training stopped at iteration {done} ({what}); the weights after that '
                  f'step are saved in {path}: `tools/train.py CONFIG --work-dir '
                  f'{runner.work_dir} --resume` goes on from there', logger='current',
                  level=40)
        return path

    def _skip_plan(self) -> int:
        """Batches of the current epoch already trained (resumed mid-epoch), else 0."""
        n = len(self.dataloader)
        done = self._iter - self._epoch * n
        if done == 0:
            return 0
        if not 0 < done <= n:
            print_log(f'resumed at iteration {self._iter}, epoch {self._epoch}, but an epoch '
                      f'has {n} batches now (dataset, batch size or number of processes '
                      'changed?): the epoch is trained from its first batch',
                      logger='current', level=30)
            return 0
        print_log(f'resuming inside epoch {self._epoch + 1}: skipping its first {done} of '
                  f'{n} batches (already trained), without loading them',
                  logger='current')
        return done

    def run_epoch(self) -> None:
        """Iterate (the rest of) one epoch."""
        self.runner.call_hook('before_train_epoch')
        self.runner.model.train()
        skip = self._skip_plan()
        bs = self.dataloader.batch_sampler
        fast_skip = self._sampler is not None and type(bs) is BatchSampler
        if self._sampler is not None:
            self._sampler.seed = self.runner.seed if self.seed_per_sample else None
            self._sampler.epoch = self._epoch
            self._sampler.skip = skip * bs.batch_size if fast_skip else 0
        if skip < len(self.dataloader):
            if self.dataloader.num_workers > 0 and not self._gc_frozen:
                # forked workers share the parent's memory copy-on-write; Python's GC
                # writes into every tracked object it visits, un-sharing those pages
                # epoch after epoch.  Moving the (long-lived) objects that exist now to
                # the permanent generation keeps the workers' GC off them.
                gc.collect()
                gc.freeze()
                self._gc_frozen = True
            # torch draws the workers' base seed from the global RNG: keep it untouched
            state = torch.get_rng_state()
            batches = iter(self.dataloader)
            torch.set_rng_state(state)
            if skip and not fast_skip:  # custom batch sampler: load and drop the batches
                for _ in range(skip):
                    next(batches)
            for idx, data_batch in enumerate(batches, start=skip):
                self.run_iter(idx, data_batch)
        self._report_bad_frames()
        self.runner.call_hook('after_train_epoch')
        self._epoch += 1

    def _report_bad_frames(self):
        n = self.dataloader.dataset.num_bad_frames
        if n != self._reported_bad:
            print_log(f'epoch {self._epoch + 1}: {n - self._reported_bad} bad frames skipped '
                      f'({n} in this run, at most {self.max_bad_frames} allowed)',
                      logger='current', level=30)
            self._reported_bad = n

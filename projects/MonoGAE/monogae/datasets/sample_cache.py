"""A memory cache of a dataset's pipeline outputs: each frame is prepared once per flip.

The main job trains 12 epochs on 400 frames with one random transform, the horizontal
flip (``RandomFlipMono3D``), so each frame has two possible pipeline outputs and the
pipeline reruns each of them about six times.  On a 2-core CPU the data-loader worker
processes that would hide this work share the cores with the training step's two
threads and slow every step down more than the pipeline costs (docs/learning.md,
sixteenth session).  With ``cache_samples=True`` (``RoadsideMono3DDataset``) the frames
are prepared in the training process and each output is kept, keyed by the frame index
and the flip, and returned as a deep copy afterwards.

Exactness: a pipeline is cached only if its transforms are known to be deterministic,
except one ``RandomFlipMono3D``; :class:`SampleCache` raises for anything else (a
random shift, photometric noise, an unknown transform).  The flip is decided by the
flip transform's own ``_choose_direction`` (the same ``numpy.random`` draw, in the same
place, as the uncached pipeline: the transforms before it draw nothing), and a missing
output is prepared with the flip forced, the global random states restored
afterwards.  So under the training loop's per-frame seeds a cached run sees the very
samples of an uncached one (tests/test_sample_cache.py).

A transform changed in place after outputs were cached (``ProgressiveResizeHook``
sets a new input scale) empties the cache: the transforms' settings (their reprs) are
compared at every draw.

Memory: one output per frame and flip, held by each process that reads the dataset
(every data-loader worker keeps its own cache): about 0.25 MB per output for a 320x192
input (``num_cached`` / ``cached_bytes``).  Meant for small datasets such as the
synthetic ones; the cache has no bound.
"""
from __future__ import annotations

import copy
from typing import Callable, Dict, Hashable, Tuple

import numpy as np
import torch
from mmengine.dataset import Compose

__all__ = ['SampleCache', 'DETERMINISTIC_TRANSFORMS']

# transforms whose output depends only on their input (by class name; a subclass must
# be listed itself).  ResizeMono3D is deterministic only with one fixed scale (checked).
DETERMINISTIC_TRANSFORMS = frozenset({
    'LoadImageFromFileMono3D', 'LoadImageFromFile', 'LoadAnnotations3D',
    'ResizeMono3D', 'GenerateGroundPlaneMap', 'GenerateCameraGroundPrior',
    'PackMonoGAEInputs', 'Pack3DDetInputs',
})


def _nbytes(obj) -> int:
    """Bytes of the tensors and arrays inside ``obj`` (dicts, lists, data samples)."""
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(_nbytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(v) for v in obj)
    if hasattr(obj, 'all_items'):  # mmengine BaseDataElement / InstanceData
        return sum(_nbytes(v) for _, v in obj.all_items())
    if hasattr(obj, 'tensor') and isinstance(obj.tensor, torch.Tensor):  # 3D boxes
        return _nbytes(obj.tensor)
    return 0


class SampleCache:
    """Pipeline outputs of a dataset, one per (frame index, flip).

    Args:
        pipeline: the dataset's ``Compose`` (``.transforms``): deterministic transforms
            (:data:`DETERMINISTIC_TRANSFORMS`) and at most one ``RandomFlipMono3D``.
        owner: name used in error messages (the dataset and its info file).

    Raises:
        ValueError: the pipeline has a random or unknown transform, two flips, or a
            resize to one of several scales.
    """

    def __init__(self, pipeline, owner: str = 'dataset') -> None:
        from ..transforms.geometric import RandomFlipMono3D
        transforms = list(getattr(pipeline, 'transforms', pipeline))
        flips = [i for i, t in enumerate(transforms) if isinstance(t, RandomFlipMono3D)]
        for t in transforms:
            name = type(t).__name__
            if isinstance(t, RandomFlipMono3D):
                if type(t) is not RandomFlipMono3D:
                    raise ValueError(f'{owner}: cache_samples=True cannot cache {name} '
                                     '(a subclass of RandomFlipMono3D)')
                continue
            if name not in DETERMINISTIC_TRANSFORMS:
                raise ValueError(
                    f'{owner}: cache_samples=True caches pipelines of deterministic '
                    f'transforms and one RandomFlipMono3D; {name} is not known to be '
                    f'deterministic (known: {sorted(DETERMINISTIC_TRANSFORMS)}): turn the '
                    'cache off for this pipeline')
            if name == 'ResizeMono3D' and not isinstance(getattr(t, 'scale', None), tuple):
                raise ValueError(f'{owner}: cache_samples=True needs ResizeMono3D with one '
                                 f'fixed scale, got scale={getattr(t, "scale", None)!r}')
        if len(flips) > 1:
            raise ValueError(f'{owner}: cache_samples=True supports one RandomFlipMono3D, '
                             f'the pipeline has {len(flips)}')
        self.owner = owner
        self.flip = transforms[flips[0]] if flips else None
        self._pipelines: Dict[bool, Callable] = {}
        if self.flip is None:
            self._pipelines[False] = pipeline
        else:
            for flipped in (False, True):
                forced = copy.copy(self.flip)  # the same settings, the flip forced
                forced.prob = 1.0 if flipped else 0.0
                forced.flip_ratio_bev_horizontal = forced.prob
                steps = list(transforms)
                steps[flips[0]] = forced
                self._pipelines[flipped] = Compose(steps)
        self._transforms = transforms
        self._store: Dict[Tuple[Hashable, bool], object] = {}
        self._signature = self.signature()
        self.hits = 0
        self.misses = 0
        self.clears = 0

    def signature(self) -> Tuple[str, ...]:
        """The settings of the pipeline's transforms (their reprs).  A transform
        changed in place (e.g. ``ProgressiveResizeHook`` setting a new scale) changes
        it, and :meth:`get` then empties the cache."""
        return tuple(repr(t) for t in self._transforms)

    def clear(self) -> None:
        """Forget every cached output."""
        self._store.clear()
        self.clears += 1

    @property
    def num_cached(self) -> int:
        return len(self._store)

    @property
    def cached_bytes(self) -> int:
        return sum(_nbytes(v) for v in self._store.values())

    def draw_flip(self) -> bool:
        """The flip of the next sample: the flip transform's own draw (``numpy.random``),
        as the uncached pipeline makes it."""
        if self.flip is None:
            return False
        return self.flip._choose_direction() is not None

    def get(self, key: Hashable, prepare: Callable[[Callable], object]):
        """The prepared sample of frame ``key`` (a deep copy of the cached one).

        ``prepare(pipeline)`` prepares the frame with the given pipeline (called on a
        miss only, with the pipeline whose flip is forced to the drawn one).  The flip
        is drawn first; a miss runs with the global random states (``random``,
        ``numpy.random``, torch's CPU generator) restored afterwards, so a hit and a
        miss consume the same random numbers.
        """
        flipped = self.draw_flip()
        sig = self.signature()
        if sig != self._signature:  # a transform was changed: the outputs are stale
            self.clear()
            self._signature = sig
        entry = (key, flipped)
        if entry in self._store:
            self.hits += 1
        else:
            self.misses += 1
            from ..engine.loops import seeded_rng
            with seeded_rng(0):  # the forced pipeline draws nothing that matters
                self._store[entry] = prepare(self._pipelines[flipped])
        return copy.deepcopy(self._store[entry])

"""An optimizer wrapper that skips a step whose gradient is not finite.

One infinite or NaN gradient entry makes ``clip_grad_norm_`` return a non-finite norm
and scale every gradient by 0 (NaN where the entry was infinite), and the optimizer
step then writes NaN into the weights: the run is lost, although the loss of that
iteration was finite (``NonFiniteLossHook`` only sees losses).  Mixed-precision
training skips such steps through its loss scaler; fp32 training has nothing alike.
:class:`SkipNonFiniteOptimWrapper` checks the gradient norm of each step (the norm the
clipping computes anyway, or one ``torch.linalg.vector_norm`` over the gradients'
norms without clipping) and, when it is not finite, leaves the weights and the
optimizer's state untouched, counts and logs the skip, and raises
``FloatingPointError`` after ``max_consecutive_skips`` skips in a row.  With finite
gradients the step is the one of mmengine's ``OptimWrapper``.
"""
from __future__ import annotations

import math
from typing import List, Optional

import torch
from mmengine.logging import print_log
from mmengine.optim import OptimWrapper

from mmdet3d.registry import OPTIM_WRAPPERS

__all__ = ['SkipNonFiniteOptimWrapper']


@OPTIM_WRAPPERS.register_module()
class SkipNonFiniteOptimWrapper(OptimWrapper):
    """``OptimWrapper`` that skips the update of an iteration whose gradient norm is
    not finite (module doc).

    Args:
        max_consecutive_skips (int): skipped steps in a row after which training stops
            with ``FloatingPointError`` (0: stop at the first one).
        **kwargs: ``OptimWrapper``'s (``optimizer``, ``clip_grad``, ...).

    Attributes:
        num_skipped (int): steps skipped so far (also logged as ``train/skipped_steps``).
    """

    def __init__(self, *args, max_consecutive_skips: int = 3, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if int(max_consecutive_skips) < 0:
            raise ValueError(f'max_consecutive_skips must be >= 0, got {max_consecutive_skips}')
        self.max_consecutive_skips = int(max_consecutive_skips)
        self.num_skipped = 0
        self._consecutive = 0
        self._norm: Optional[float] = None

    def _params_with_grad(self) -> List[torch.Tensor]:
        return [p for g in self.optimizer.param_groups for p in g['params']
                if p.requires_grad and p.grad is not None]

    def _clip_grad(self) -> None:
        """mmengine's clipping, keeping the norm it computed (None for value clipping)."""
        params = self._params_with_grad()
        self._norm = None
        if params:
            grad = self.clip_func(params, **self.clip_grad_kwargs)
            if grad is not None:
                self._norm = float(grad)
                self.message_hub.update_scalar(f'train/{self.grad_name}', self._norm)

    def _grad_norm(self) -> float:
        params = self._params_with_grad()
        if not params:
            return 0.0
        norms = torch.stack([torch.linalg.vector_norm(p.grad.detach().float())
                             for p in params])
        return float(torch.linalg.vector_norm(norms))

    def step(self, **kwargs) -> None:
        if self.clip_grad_kwargs:
            self._clip_grad()
        norm = self._norm if self.clip_grad_kwargs and self._norm is not None \
            else self._grad_norm()
        if not math.isfinite(norm):
            self.num_skipped += 1
            self._consecutive += 1
            self.message_hub.update_scalar('train/skipped_steps', self.num_skipped)
            if self._consecutive > self.max_consecutive_skips:
                raise FloatingPointError(
                    f'the gradient norm was {norm} in {self._consecutive} steps in a row '
                    f'(max_consecutive_skips={self.max_consecutive_skips}); '
                    f'{self.num_skipped} steps skipped in all: training stops with the '
                    'weights of the last finite step')
            print_log(f'SkipNonFiniteOptimWrapper: gradient norm {norm}: step skipped, '
                      f'weights unchanged ({self.num_skipped} skipped so far)',
                      logger='current', level=30)
            return
        self._consecutive = 0
        self.optimizer.step(**kwargs)

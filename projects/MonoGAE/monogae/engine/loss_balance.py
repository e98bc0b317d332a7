"""How strongly each loss pulls the shared modules: per-loss gradient norms.

The detector sums some thirty losses (the decoder layers' ``d{i}.*``, the last layer's,
the dense head's ``enc.*``, the ground module's).  Under global gradient clipping and
Adam's per-parameter normalisation, what a shared module (backbone, neck, encoder,
decoder) learns follows the losses whose gradients dominate its parameters', not the
losses' values.  :func:`loss_gradient_norms` measures them: for each loss family (the
name after the last dot, so ``d0.loss_center``, ``loss_center`` and
``enc.loss_center`` are one family: the projected centre's), the L2 norm of its summed
gradient with respect to each module's parameters, averaged over batches.
"""
from collections import defaultdict
from typing import Dict, Iterable, Sequence

import torch

__all__ = ['loss_family', 'loss_gradient_norms']


def loss_family(key: str) -> str:
    """``'d1.loss_depth_ground'`` -> ``'loss_depth_ground'`` (the layer prefix off)."""
    return key.rsplit('.', 1)[-1]


def loss_gradient_norms(model: torch.nn.Module, batches: Iterable, num_batches: int,
                        modules: Sequence[str] = ('backbone', 'neck', 'encoder',
                                                  'decoder')
                        ) -> Dict[str, Dict[str, float]]:
    """Mean over ``num_batches`` training batches (mmengine data batches, through the
    model's data preprocessor) of ``|d(family loss) / d(module parameters)|_2``.

    Args:
        model: an mmengine model whose ``forward(mode='loss')`` returns a dict of
            losses; it runs in training mode (BatchNorm on batch statistics, as in
            training).  Its buffers (BatchNorm running statistics) and its mode are
            restored afterwards, its parameters are not changed and their ``.grad``
            is left untouched.
        batches: iterable of data batches (e.g. the training data loader).
        num_batches: how many to average over (>= 1).
        modules: names of the model's child modules to measure (missing ones are
            skipped).

    Returns:
        ``{family: {module: mean norm}}``, plus for each family ``'total'``: the norm
        over all the measured modules together.  Families whose losses do not reach a
        module have 0 there.

    Raises:
        ValueError: ``num_batches < 1``, no batch, or no measured module.
        FloatingPointError: a loss is not finite (named).
    """
    if int(num_batches) < 1:
        raise ValueError(f'loss_gradient_norms: num_batches must be >= 1, got {num_batches}')
    params = {name: [p for p in getattr(model, name).parameters() if p.requires_grad]
              for name in modules if isinstance(getattr(model, name, None), torch.nn.Module)}
    params = {k: v for k, v in params.items() if v}
    if not params:
        raise ValueError(f'loss_gradient_norms: the model has none of the modules {modules}')
    flat = [p for ps in params.values() for p in ps]
    param_names = set(dict(model.named_parameters()))
    buffers = {k: v.clone() for k, v in model.state_dict().items()
               if k not in param_names}
    was_training = model.training
    sums: Dict[str, Dict[str, float]] = defaultdict(lambda: defaultdict(float))
    n = 0
    model.train()
    try:
        for data in batches:
            if n >= int(num_batches):
                break
            data = model.data_preprocessor(data, True)
            losses = model(**data, mode='loss')
            families: Dict[str, torch.Tensor] = {}
            for key, value in losses.items():
                if 'loss' not in key or not torch.is_tensor(value) or \
                        not value.requires_grad:
                    continue
                if not torch.isfinite(value).all():
                    raise FloatingPointError(f'loss_gradient_norms: {key} is not finite '
                                             f'({value.detach()})')
                fam = loss_family(key)
                families[fam] = families[fam] + value.sum() if fam in families \
                    else value.sum()
            for fam, value in families.items():
                # one backward pass per family over all the measured parameters
                grads = iter(torch.autograd.grad(value, flat, retain_graph=True,
                                                 allow_unused=True))
                total = 0.0
                for name, ps in params.items():
                    sq = sum(float((g.double() ** 2).sum())
                             for g in (next(grads) for _ in ps) if g is not None)
                    sums[fam][name] += sq ** 0.5
                    total += sq
                sums[fam]['total'] += total ** 0.5
            n += 1
    finally:
        with torch.no_grad():
            state = model.state_dict()
            for k, v in buffers.items():
                state[k].copy_(v)
        model.train(was_training)
    if n == 0:
        raise ValueError('loss_gradient_norms: no batch')
    return {fam: {k: v / n for k, v in per.items()} for fam, per in sums.items()}

"""SkipNonFiniteOptimWrapper: a step with a non-finite gradient norm leaves the weights
and the optimizer's state as they were; finite steps are OptimWrapper's."""
import copy
import os.path as osp

import pytest
import torch
from mmengine.config import Config
from mmengine.logging import MessageHub
from mmengine.optim import OptimWrapper, build_optim_wrapper

import monogae  # noqa: F401  (registers the wrapper)
from monogae.engine import SkipNonFiniteOptimWrapper

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))


def _net():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.ReLU(), torch.nn.Linear(3, 1))


def _loss(net, bad=False):
    x = torch.arange(8.0).reshape(2, 4) / 8
    loss = net(x).pow(2).sum()
    if bad:  # a finite loss, one infinite gradient entry
        loss.backward()
        net[0].weight.grad[0, 0] = float('inf')
        return None
    return loss


@pytest.mark.parametrize('clip', [dict(max_norm=1.0), None])
def test_non_finite_step_is_skipped_and_finite_steps_are_optimwrappers(clip):
    MessageHub.get_instance('test_engine_optim')
    net, ref = _net(), _net()
    kw = dict(clip_grad=clip) if clip else {}
    ow = SkipNonFiniteOptimWrapper(torch.optim.AdamW(net.parameters(), lr=1e-2),
                                   max_consecutive_skips=1, **kw)
    ow_ref = OptimWrapper(torch.optim.AdamW(ref.parameters(), lr=1e-2), **kw)
    for _ in range(3):  # finite steps: the same as OptimWrapper's
        ow.update_params(_loss(net))
        ow_ref.update_params(_loss(ref))
    for a, b in zip(net.parameters(), ref.parameters()):
        assert torch.equal(a, b)
    before = copy.deepcopy(net.state_dict())
    state = copy.deepcopy(ow.optimizer.state_dict())
    _loss(net, bad=True)  # an infinite gradient entry
    ow.step()
    ow.zero_grad()
    assert ow.num_skipped == 1
    for k, v in net.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert ow.optimizer.state_dict()['state'][0]['step'] == state['state'][0]['step']
    assert ow.message_hub.get_scalar('train/skipped_steps').current() == 1
    # a finite step resets the count of skips in a row; two in a row stop training
    ow.update_params(_loss(net))
    _loss(net, bad=True)
    ow.step()
    ow.zero_grad()
    _loss(net, bad=True)
    with pytest.raises(FloatingPointError, match='2 steps in a row'):
        ow.step()
    assert all(torch.isfinite(p).all() for p in net.parameters())


def test_the_main_jobs_config_builds_it():
    from mmengine.registry import init_default_scope
    init_default_scope('mmdet3d')  # as the runner of a config does
    cfg = Config.fromfile(osp.join(ROOT, 'configs/monogae_r18_synthetic.py'))
    assert cfg.optim_wrapper.type == 'SkipNonFiniteOptimWrapper'
    ow = build_optim_wrapper(_net(), copy.deepcopy(cfg.optim_wrapper))
    assert isinstance(ow, SkipNonFiniteOptimWrapper) and ow.max_consecutive_skips == 3
    with pytest.raises(ValueError, match='max_consecutive_skips'):
        SkipNonFiniteOptimWrapper(torch.optim.SGD(_net().parameters(), lr=0.1),
                                  max_consecutive_skips=-1)

"""The configs' optimiser: fused AdamW, the same update as the per-tensor one."""
import os.path as osp

import pytest
import torch
import torch.nn as nn
from mmengine.config import Config
from mmengine.optim import build_optim_wrapper
from mmengine.registry import init_default_scope

import monogae  # noqa: F401  (registers the configs' SkipNonFiniteOptimWrapper)

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))


def _net(seed):
    torch.manual_seed(seed)
    # no bias before the BatchNorm: its gradient is zero up to rounding, and Adam
    # turns rounding noise into full steps
    return nn.Sequential(nn.Conv2d(3, 4, 3, bias=False), nn.BatchNorm2d(4), nn.Flatten(),
                         nn.Linear(4 * 6 * 6, 2))


@pytest.mark.parametrize('config,betas', [
    # the paper's recipe: AdamW's default moments
    ('configs/monogae_r50.py', (0.9, 0.999)),
    # the main job's: a second moment of about 20 steps (docs/learning.md, rows B95)
    ('configs/monogae_r18_synthetic.py', (0.9, 0.95))])
def test_configs_build_a_fused_adamw(config, betas):
    cfg = Config.fromfile(osp.join(ROOT, config))
    init_default_scope('mmdet3d')  # the plugin's wrappers live in mmdet3d's registry
    ow = build_optim_wrapper(_net(0), cfg.optim_wrapper)
    opt = ow.optimizer
    assert isinstance(opt, torch.optim.AdamW)
    assert opt.defaults['fused'] is True and not opt.defaults['foreach']
    assert opt.defaults['lr'] == cfg.optim_wrapper.optimizer.lr
    assert tuple(opt.defaults['betas']) == betas


def test_fused_adamw_takes_the_per_tensor_step():
    """Ten clipped steps of the fused and the foreach AdamW give the same weights."""
    nets = [_net(0), _net(0)]
    opts = [torch.optim.AdamW(nets[0].parameters(), lr=1e-2, weight_decay=1e-2,
                              fused=True),
            torch.optim.AdamW(nets[1].parameters(), lr=1e-2, weight_decay=1e-2,
                              foreach=True)]
    g = torch.Generator().manual_seed(1)
    for _ in range(10):
        x = torch.randn(4, 3, 8, 8, generator=g)
        for net, opt in zip(nets, opts):
            opt.zero_grad()
            net(x).pow(2).sum().backward()
            nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
    moved = False
    for p0, p1, init in zip(nets[0].parameters(), nets[1].parameters(),
                            _net(0).parameters()):
        torch.testing.assert_close(p0, p1, rtol=1e-5, atol=1e-6)
        moved |= not torch.allclose(p0, init)
    assert moved

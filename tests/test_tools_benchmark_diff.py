"""tools/benchmark.py's comparison of a rewritten model with the model as built."""
import importlib.util
import os.path as osp

import torch

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))


def _tool():
    spec = importlib.util.spec_from_file_location('benchmark_tool',
                                                  osp.join(ROOT, 'tools', 'benchmark.py'))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Fixed(torch.nn.Module):
    """A 'model' whose tensor-mode outputs are given."""

    def __init__(self, outs):
        super().__init__()
        self.outs = outs

    def data_preprocessor(self, data, training):
        return {}

    def forward(self, mode='tensor'):
        return self.outs


def _outs(seed=0):
    g = torch.Generator().manual_seed(seed)
    L, B, Q = 2, 2, 6
    return dict(center=torch.rand(L, B, Q, 2, generator=g),
                cls=torch.randn(L, B, Q, 3, generator=g),
                depth=torch.rand(L, B, Q, generator=g) * 50,
                ground_map=torch.randn(2, 4, 3, 5, generator=g))


def test_reordered_queries_are_paired_and_a_real_difference_is_reported():
    diff = _tool().raw_output_diff
    a = _outs()
    perm = torch.tensor([3, 0, 5, 1, 2, 4])
    b = {k: (v[:, :, perm] if k != 'ground_map' else v.clone()) for k, v in a.items()}
    assert diff(_Fixed(a), _Fixed(b), None) == (0.0, 0)
    # a query selected at another cell is left out and counted
    c = {k: v.clone() for k, v in b.items()}
    c['center'][0, 1, 2] += 0.5
    c['depth'][0, 1, 2] += 100.0
    assert diff(_Fixed(a), _Fixed(c), None) == (0.0, 1)
    # a changed output of a paired query, and of the dense ground map, are reported
    d = {k: v.clone() for k, v in b.items()}
    d['depth'][1, 0, 4] += 0.25
    got, n = diff(_Fixed(a), _Fixed(d), None)
    assert n == 0 and abs(got - 0.25) < 1e-5
    e = {k: v.clone() for k, v in b.items()}
    e['ground_map'][1, 2, 0, 3] -= 0.125
    got, n = diff(_Fixed(a), _Fixed(e), None)
    assert n == 0 and abs(got - 0.125) < 1e-6

"""loss_gradient_norms / tools/loss_balance.py: per-loss gradient norms on the shared
modules."""
import copy
import os.path as osp

import pytest
import torch
from mmengine import Config

import monogae  # noqa: F401
from monogae.engine import loss_family, loss_gradient_norms
from monogae.models.testing import build_seeded, make_fake_batch

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
SMALL = osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py')

pytestmark = pytest.mark.usefixtures('one_thread')


def _model(center_weight=5.0):
    cfg = copy.deepcopy(Config.fromfile(SMALL).model)
    cfg.num_queries = 20
    cfg.bbox_head.loss_center.loss_weight = center_weight
    return build_seeded(cfg, seed=0)


def test_loss_family_drops_the_layer_prefix():
    assert loss_family('d1.loss_depth_ground') == 'loss_depth_ground'
    assert loss_family('enc.loss_center') == 'loss_center'
    assert loss_family('loss_cls') == 'loss_cls'


def test_norms_scale_with_the_loss_weight_and_leave_the_model_unchanged():
    """The projected centre's family is linear in its loss weight (x10 -> x10 on every
    module), the other families do not move, the model's buffers, mode and gradients
    are as before, and a module no loss reaches is absent."""
    batch = make_fake_batch(2, (64, 128), num_objects=(4, 2), seed=3)
    a_model = _model(5.0)
    bn = [m for m in a_model.modules() if isinstance(m, torch.nn.BatchNorm2d)][0]
    before = bn.running_mean.clone()
    a_model.eval()
    a = loss_gradient_norms(a_model, [copy.deepcopy(batch)] * 2, 2)
    assert not a_model.training and torch.equal(bn.running_mean, before)
    assert all(p.grad is None for p in a_model.parameters())
    b = loss_gradient_norms(_model(50.0), [copy.deepcopy(batch)], 1)
    assert {'loss_center', 'loss_dim', 'loss_angle', 'loss_heatmap'} <= set(a)
    # (at initialisation the decoder's box branches end in zero layers: no centre
    # gradient reaches the decoder yet)
    for module in ('backbone', 'neck', 'encoder', 'decoder', 'total'):
        assert a['loss_center'][module] > 0 or module == 'decoder'
        assert b['loss_center'][module] == pytest.approx(10 * a['loss_center'][module],
                                                          rel=1e-4)
        assert b['loss_dim'][module] == pytest.approx(a['loss_dim'][module], rel=1e-4)
    # the heatmap loss is the dense head's: it does not reach the decoder
    assert a['loss_heatmap']['decoder'] == 0.0


def test_bad_arguments_are_named():
    model = _model()
    with pytest.raises(ValueError, match='num_batches'):
        loss_gradient_norms(model, [], 0)
    with pytest.raises(ValueError, match='no batch'):
        loss_gradient_norms(model, [], 1)
    with pytest.raises(ValueError, match='none of the modules'):
        loss_gradient_norms(model, [], 1, modules=('nothing', ))


def test_cli_on_a_tiny_dataset(tmp_path, capsys):
    """tools/loss_balance.py end to end: the config's training loader on 2 synthetic
    frames, a saved checkpoint; the table and the JSON name the families; a missing
    checkpoint is named."""
    import importlib.util
    import json

    from monogae.engine.testing import tiny_config_and_checkpoint
    config, ckpt = tiny_config_and_checkpoint(str(tmp_path), frames=2, val_frames=1)
    spec = importlib.util.spec_from_file_location(
        'tool_loss_balance', osp.join(ROOT, 'tools', 'loss_balance.py'))
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    out = str(tmp_path / 'norms.json')
    norms = tool.main([config, ckpt, '--batches', '1', '--json', out])
    assert 'loss_center' in norms and norms['loss_center']['total'] > 0
    saved = json.loads(open(out).read())
    assert saved['batches'] == 1 and set(saved['norms']) == set(norms)
    assert 'loss_center' in capsys.readouterr().out
    with pytest.raises(SystemExit, match='nope.pth'):
        tool.main([config, str(tmp_path / 'nope.pth')])
    with pytest.raises(SystemExit, match='--batches'):
        tool.main([config, ckpt, '--batches', '0'])

"""monogae.compat memoises yapf's formatting of mmengine's config text (item 3)."""
import os.path as osp

import monogae  # noqa: F401  (applies monogae.compat)
from mmengine.config import Config
from mmengine.config import config as mm_config

from monogae.compat import _memoised_format_code

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))


def test_config_text_is_formatted_once_and_unchanged():
    patched = mm_config.FormatCode
    assert hasattr(patched, 'cache'), 'monogae.compat did not memoise FormatCode'
    cfg = Config.fromfile(osp.join(ROOT, 'configs', 'monogae_r18_synthetic.py'))
    calls = []

    def counting(text, *args, **kwargs):
        calls.append(text)
        return patched.__wrapped__(text, *args, **kwargs)

    mm_config.FormatCode = _memoised_format_code(counting)
    try:
        first = cfg.pretty_text
        second = cfg.pretty_text
        assert first == second and len(calls) == 1
        # a changed config is formatted anew
        cfg.merge_from_dict({'train_cfg.max_epochs': 3})
        third = cfg.pretty_text
        assert len(calls) == 2 and 'max_epochs=3' in third
        # the same text as yapf without the cache
        mm_config.FormatCode = patched.__wrapped__
        assert cfg.pretty_text == third
    finally:
        mm_config.FormatCode = patched


def test_memoised_format_code_keys_on_style_and_bounds_its_cache():
    seen = []

    def fake(text, style_config=None):
        seen.append((text, style_config))
        return text.upper() + str(style_config), True

    f = _memoised_format_code(fake)
    assert f('a', style_config={'x': 1}) == ('A' + str({'x': 1}), True)
    assert f('a', style_config={'x': 1})[0] == 'A' + str({'x': 1})
    assert f('a', style_config={'x': 2})[0] == 'A' + str({'x': 2})
    assert len(seen) == 2
    for i in range(20):
        f(f't{i}')
    assert len(f.cache) <= 8

# A/B (docs/learning.md): the small config with progressive resizing: the first half of
# the epochs at 224x128 (a training step costs about half of one at 320x192), the second
# half at the config's 320x192 input (monogae.engine.ProgressiveResizeHook; validation
# and test stay at 320x192).
_base_ = ['../monogae_r18_synthetic.py']
custom_hooks = [
    dict(type='ProgressiveResizeHook', scales=[(224, 128), _base_.input_size],
         switch_at=[0.0, 0.5]),
]

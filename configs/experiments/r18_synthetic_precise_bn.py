# A/B (docs/learning.md): the small config with the BatchNorm statistics recomputed over
# 200 training frames after each validated epoch and the last one (PreciseBNHook: the
# average over those frames under the final weights instead of the exponential average
# of batch-of-2 statistics).  Training is unchanged.
_base_ = ['../monogae_r18_synthetic.py']
custom_hooks = [dict(type='PreciseBNHook', num_samples=200)]

# A/B (docs/learning.md): the small config + an exponential moving average of the weights
# (mmdet's ExpMomentumEMA through mmengine's EMAHook; validation and the saved
# checkpoint's state_dict use the averaged weights).
_base_ = ['../monogae_r18_synthetic.py']
custom_hooks = [
    dict(type='EMAHook', ema_type='mmdet.ExpMomentumEMA', momentum=0.01, gamma=50,
         update_buffers=True,
         priority=49),
]

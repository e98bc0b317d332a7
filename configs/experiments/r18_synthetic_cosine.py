# A/B (docs/learning.md): the small config with a cosine decay of the learning rate to
# 1 % over the run (iteration by iteration) instead of one step at 80 % of the run.
_base_ = ['../monogae_r18_synthetic.py']
max_epochs = 60
param_scheduler = [
    dict(type='CosineAnnealingLR', begin=0, end=max_epochs, T_max=max_epochs, by_epoch=True,
         eta_min_ratio=0.01, convert_to_iter_based=True),
    dict(type='LinearLR', start_factor=1.0, by_epoch=False, begin=0, end=30),
]

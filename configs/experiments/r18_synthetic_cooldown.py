# A/B (docs/learning.md, twentieth session): the small config with a linear cooldown of
# the learning rate over the last 20 % of the run (iteration by iteration, to 1 %)
# instead of one step x0.1 at 90 % of the run ("warm-up, stable, decay").
# tools/demo.py --epochs N keeps the cooldown's fraction of the run.
_base_ = ['../monogae_r18_synthetic.py']
max_epochs = 60
cooldown = 0.2
param_scheduler = [
    dict(type='LinearLR', start_factor=1.0, end_factor=0.01,
         begin=(1 - cooldown) * max_epochs, end=max_epochs, by_epoch=True,
         convert_to_iter_based=True),
    dict(type='LinearLR', start_factor=1.0, by_epoch=False, begin=0, end=30),
]

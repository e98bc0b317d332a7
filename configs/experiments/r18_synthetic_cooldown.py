# A/B (docs/learning.md, twentieth session): the small config with a linear cooldown of
# the learning rate over the last 40 % of the run (iteration by iteration, to 1 %)
# instead of one step x0.1 at 90 % of the run ("warm-up, stable, decay").
# tools/demo.py --epochs N keeps the cooldown's fraction of the run; another fraction:
# --cfg-options param_scheduler.0.begin=9.6 (the last 20 % of 12 epochs).
# Rows LC40 (four training seeds of the main job): Car AP3D 25.98 / 29.59 / 24.08 / 22.86
# against the default's 27.48 / 23.93 / 24.60 / 25.65 (mean 25.63 against 25.42; flip
# TTA 33.12 against 32.49): equal within the spread between seeds; an option.
_base_ = ['../monogae_r18_synthetic.py']
max_epochs = 60
cooldown = 0.4
param_scheduler = [
    dict(type='LinearLR', start_factor=1.0, end_factor=0.01,
         begin=(1 - cooldown) * max_epochs, end=max_epochs, by_epoch=True,
         convert_to_iter_based=True),
    dict(type='LinearLR', start_factor=1.0, by_epoch=False, begin=0, end=30),
]

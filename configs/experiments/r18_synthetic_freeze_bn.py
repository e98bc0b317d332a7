# A/B (docs/learning.md, twenty-first session): the small config whose last epoch (the
# one after the learning-rate decay, epoch 12 of the main job's 12) trains with the
# BatchNorm statistics that the test uses: at its start FreezeBNHook recomputes them
# over 400 training frames (precise BN) and keeps every BatchNorm layer in eval mode
# from then on (the affine weights still train).  begin_epoch is the main job's
# (12 epochs, the decay after 11); `tools/demo.py --epochs N` does not move it: add
# `--cfg-options custom_hooks.0.begin_epoch=M` for another length.
_base_ = ['../monogae_r18_synthetic.py']
custom_hooks = [dict(type='FreezeBNHook', begin_epoch=11, num_samples=400)]

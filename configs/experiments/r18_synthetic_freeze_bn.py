# A/B (docs/learning.md, twenty-first session): the small config whose last epoch (the
# one after the learning-rate decay, epoch 12 of the main job's 12) trains with the
# BatchNorm statistics that the test uses: at its start FreezeBNHook recomputes them
# over 400 training frames (precise BN) and keeps every BatchNorm layer in eval mode
# from then on (the affine weights still train).  `tools/demo.py --epochs N` moves
# begin_epoch with the decay.
_base_ = ['../monogae_r18_synthetic.py']
custom_hooks = [dict(type='FreezeBNHook', begin_epoch=11, num_samples=400)]

# MonoGAE paper schedule: AdamW lr 2e-4, weight decay 1e-5, batch 8, 200 epochs,
# lr x0.1 at epochs 125 and 160.
max_epochs = 200
train_cfg = dict(type='EpochBasedTrainLoop', max_epochs=max_epochs, val_interval=10)
val_cfg = dict(type='ValLoop')
test_cfg = dict(type='TestLoop')

# fused AdamW: one kernel per step instead of one per parameter group and operation
# (torch >= 2.4 on CPU and CUDA; the same update: tests/test_foundation_optim.py); on
# the small config's training step x0.91 (tools/benchmark_variants.py, docs/learning.md)
optim_wrapper = dict(
    type='OptimWrapper',
    optimizer=dict(type='AdamW', lr=2e-4, weight_decay=1e-5, fused=True),
    clip_grad=dict(max_norm=0.1, norm_type=2))

param_scheduler = [
    dict(type='MultiStepLR', begin=0, end=max_epochs, by_epoch=True,
         milestones=[125, 160], gamma=0.1)
]

# the paper's batch: 8 images in total
auto_scale_lr = dict(enable=False, base_batch_size=8)

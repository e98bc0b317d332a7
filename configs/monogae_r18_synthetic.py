# Small MonoGAE for CPU training on the synthetic DAIR-V2X-I-format data
# (tools/make_synthetic.py + tools/create_data.py -> data/synthetic_dair/).  Same structure
# as monogae_r50.py; only sizes (ResNet-18 without ImageNet init, 128 channels, 4 heads,
# 2 points, 50 queries, 2/1/2 blocks; a 320x192 input, see below) and the schedule
# differ.
_base_ = [
    './_base_/datasets/synthetic_dair_mono3d.py',
    './_base_/models/monogae_r18_small.py',
    './_base_/schedules/monogae_adamw_200e.py',
    './_base_/default_runtime.py',
]
custom_imports = dict(imports=['monogae'], allow_failed_imports=False)

class_names = ['Car', 'Pedestrian', 'Cyclist']
model = dict(
    bbox_head=dict(num_classes=len(class_names), class_names=class_names,
                   depth_bias_init=40.0,
                   # every decoder layer refines the dense head's prediction of its
                   # selected cell (residuals on all attributes; docs/learning.md, row N:
                   # Car AP3D 4.40 -> 8.98, AP2D 49.3 -> 62.4 after the same 1200 steps)
                   refine_proposals=True,
                   # the 8 projected box corners as an auxiliary target of the dense head
                   # and the decoder (docs/learning.md, rows KP: Car AP3D 9.32 -> 12.87
                   # and 7.46 -> 8.25 for two seeds, AP2D +2.7 / +3.9, same 1200 steps)
                   with_keypoints=True,
                   # heading and 3D size weighted x4 (paper: 1): with features learned
                   # from scratch the 2D losses otherwise dominate the shared layers
                   # (docs/learning.md, row E)
                   loss_angle=dict(type='MultiBinAngleLoss', num_bins=12, loss_weight=4.0),
                   loss_dim=dict(type='mmdet.L1Loss', loss_weight=4.0),
                   # the projected centre's L1 x30 (paper: 5), in both heads: at 5 its
                   # gradient on the backbone was 1 % of the size's and the heading's
                   # (tools/loss_balance.py), the trunk learned little for the centre
                   # that the ground-plane depth follows (docs/learning.md, twenty-first
                   # session: x10, rows C50: Car AP3D 27.48 / 23.93 / 24.60 / 25.65 ->
                   # 28.96 / 25.26 / 24.30 / 27.19 for four training seeds; x30, rows
                   # C150: 27.78 / 33.68 / 30.32 / 30.55, mean 30.58, flip TTA mean
                   # 32.49 -> 37.27, Cars at 3D IoU >= 0.5 up on all four seeds)
                   loss_center=dict(type='mmdet.L1Loss', loss_weight=150.0)),
    # dense supervision of the encoder's stride-8 tokens + top-k query selection
    # (docs/learning.md: the decisive change for short schedules), its predictions
    # made on the stride-4 grid: the stride-8 tokens upsampled and added to a
    # projection of the backbone's stride-4 stage, which bypasses the neck
    # (docs/learning.md, rows F4_320: Car AP3D 10.90 / 8.30 -> 17.60 / 16.45 for two
    # training seeds, AP2D 63.4 / 59.6 -> 70.1 / 71.6, recall 76 -> 84 %, after the same
    # 2400 steps at 320x192, at the same step time)
    backbone=dict(out_indices=(0, 1, 2, 3)),
    fine_feature_index=0,
    # the decoder's deformable cross-attention also samples that stride-4 map (a fifth
    # level): the layers that refine the projected centre see the finest features
    # (docs/learning.md, rows FL: Car AP3D 15.80 -> 20.65 / 17.78 for two training
    # seeds, with flip TTA 16.93 -> 27.96 / 19.31; depth at 30-60 m 0.93 -> 0.78 /
    # 0.81 m; x1.18 step time)
    decoder_fine_level=True,
    proposal_head=dict(type='DenseProposalHead', level=0, reg_radius=1,
                       depth_bias_init=40.0,
                       fine_channels=32),  # half-width ResNet-18: 32 channels at 1/4
    # the camera ground prior (monogae.ground.camera_prior; see the pipelines below):
    # the plane map is a residual on the camera ground map, and the ground-plane depth
    # candidates of both heads sample that map itself (docs/learning.md, rows CPD: Car
    # AP3D 20.65 / 17.78 -> 21.82 / 21.38 for two training seeds, flip TTA 27.96 /
    # 19.31 -> 29.90 / 25.85, after the same 2400 steps; with the true projected centre
    # the camera map's depth is 0.22 m off at 30-60 m, the predicted map's 0.76 m)
    ground_prior='camera_map',
    ground_depth_map='prior',
    # one residual block in the plane-map predictor instead of the paper's two: the
    # same AP for 5 % fewer FLOPs (2.71 -> 2.57 GFLOP per image; docs/learning.md, rows
    # GP1: Car AP3D 25.34 / 22.33 for two training seeds against 21.70 / 22.68, flip
    # TTA 32.50 / 28.22 against 28.55 / 27.00, after the same 2400 steps)
    ground_module=dict(num_pred_blocks=1),
    # test time: scores x depth confidence exp(-sigma) (3D boxes ranked by how sure
    # their depth is) and per-class 2D NMS of duplicate queries (docs/learning.md)
    test_cfg=dict(max_per_img=50, score_thr=0.05, depth_score=True, nms_iou_thr=0.5))
# batch 2: four times the updates of batch 8 in about the same training time on a
# 2-core CPU, and better after the same epochs (docs/learning.md, rows H and J:
# Car AP2D 28.4 / 40.2 / 49.3 at batch 8 / 4 / 2; the paper: batch 8 on a GPU)
train_dataloader = dict(batch_size=2)

# network input 320x192 (the images are 480x270): a training step costs about half of
# one at 480x288 on a 2-core CPU, and twice the steps at 320x192 learn about as much as
# the steps at 480x288 in 80 % of the time (docs/learning.md, rows R320_12e: Car AP3D
# 10.90 / 8.30 for two training seeds after 2400 steps at 320x192 in 1194 / 1279 s
# against 12.87 / 8.25 after 1200 steps at 480x288, 1545 s; the main job trains 12
# epochs).  Every camera parameter follows the resize (ResizeMono3D scales cam2img);
# predictions are mapped back to the original image.
input_size = (320, 192)
train_pipeline = _base_.train_pipeline
assert train_pipeline[2]['type'] == 'ResizeMono3D', train_pipeline[2]
train_pipeline[2]['scale'] = input_size
test_pipeline = _base_.test_pipeline
assert test_pipeline[1]['type'] == 'ResizeMono3D', test_pipeline[1]
test_pipeline[1]['scale'] = input_size

# The camera ground prior: a roadside camera does not move, so the bottom centres of the
# objects of all its training frames measure the ground it sees.  tools/create_data.py
# writes them per camera (dair_v2x_i_camera_ground_points.pkl beside the info files,
# training split only); GenerateCameraGroundPrior (after the last augmentation) turns
# them into the camera ground map of each frame (a training frame's without its own
# objects; a camera without points: its calibrated plane).  The plane-map loss then
# supervises only the cells a frame's own objects refine (refined_cells_only):
# elsewhere the frame's target is the calibrated plane, which would pull the map away
# from the camera's measured ground.  configs/experiments/r18_synthetic_denorm_prior.py
# is the same config on the calibrated plane alone.
prior_step = dict(type='GenerateCameraGroundPrior', stride={{_base_.ground_map_stride}})
assert train_pipeline[4]['type'] == 'GenerateGroundPlaneMap', train_pipeline[4]
train_pipeline[4]['refined_cells_only'] = True
train_pipeline.insert(-1, prior_step)
test_pipeline.insert(-1, prior_step)
camera_ground_points = 'dair_v2x_i_camera_ground_points.pkl'  # relative to data_root
# The training frames are prepared in the training process and kept in memory, one per
# frame and flip (cache_samples, monogae.datasets.sample_cache: the same samples as
# without it), without data-loader workers: on a 2-core CPU the workers share the cores
# with the step's two threads and slow each step more than the pipeline costs
# (docs/learning.md, sixteenth session: 0.393 -> 0.305 s a step in the third epoch;
# about 80 MB for the 400 synthetic frames at 320x192).
train_dataloader = dict(batch_size=2, num_workers=0, persistent_workers=False, dataset=dict(
    pipeline=train_pipeline, camera_ground_points=camera_ground_points,
    cache_samples=True))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline,
                                   camera_ground_points=camera_ground_points))
test_dataloader = val_dataloader

# short CPU schedule: higher lr, 60 epochs, decay at 40 and 52
max_epochs = 60
train_cfg = dict(type='EpochBasedTrainLoop', max_epochs=max_epochs, val_interval=20)
# a step whose gradient norm is not finite is skipped (weights unchanged, counted and
# logged; training stops after 3 in a row): monogae.engine.optim
# AdamW's second moment with a memory of about 20 steps (betas (0.9, 0.95); PyTorch's
# default 0.999): better in both training seeds of the main job (docs/learning.md,
# nineteenth session, rows B95: Car AP3D 24.96 / 22.33 -> 27.48 / 23.93 after the same
# 2400 steps, flip TTA 26.22 / 28.22 -> 30.30 / 33.24; betas (0.9, 0.99) in between:
# 25.78 / 23.76)
optim_wrapper = dict(type='SkipNonFiniteOptimWrapper',
                     optimizer=dict(lr=5e-4, betas=(0.9, 0.95)),
                     clip_grad=dict(max_norm=1.0))
param_scheduler = [
    dict(type='MultiStepLR', begin=0, end=max_epochs, by_epoch=True, milestones=[40, 52],
         gamma=0.1),
    # linear warm-up over the first iterations (start_factor=1.0 turns it off)
    dict(type='LinearLR', start_factor=1.0, by_epoch=False, begin=0, end=30),
]
default_hooks = dict(logger=dict(interval=10), checkpoint=dict(interval=20))

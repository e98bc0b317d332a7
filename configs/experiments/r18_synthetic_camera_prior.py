# A/B variant of the small config (docs/learning.md): the plane map is a residual on the
# camera ground map -- the calibrated plane refined by the ground points of all training
# annotations of the frame's fixed camera (monogae.ground.camera_prior; the file
# dair_v2x_i_camera_ground_points.pkl that tools/create_data.py writes from the
# training split) -- instead of on the calibrated plane alone, in training and at test
# time.  The plane-map loss then supervises only the cells a frame's own objects refine
# (refined_cells_only): elsewhere the frame's target is the calibrated plane, which
# would pull the map away from the camera's measured ground.
_base_ = ['../monogae_r18_synthetic.py']

input_size = (480, 288)
ground_map_stride = 16
train_pipeline = [
    dict(type='LoadImageFromFileMono3D'),
    dict(type='LoadAnnotations3D', with_bbox=True, with_label=True, with_attr_label=False,
         with_bbox_3d=True, with_label_3d=True, with_bbox_depth=True),
    dict(type='ResizeMono3D', scale=input_size, keep_ratio=False),
    dict(type='RandomFlipMono3D', flip_ratio=0.5),
    dict(type='GenerateGroundPlaneMap', mode='refined', stride=ground_map_stride,
         refined_cells_only=True),
    dict(type='GenerateCameraGroundPrior', stride=ground_map_stride),
    dict(type='PackMonoGAEInputs',
         keys=['img', 'gt_bboxes', 'gt_bboxes_labels', 'gt_bboxes_3d', 'gt_labels_3d',
               'centers_2d', 'depths']),
]
test_pipeline = [
    dict(type='LoadImageFromFileMono3D'),
    dict(type='ResizeMono3D', scale=input_size, keep_ratio=False),
    dict(type='GenerateCameraGroundPrior', stride=ground_map_stride),
    dict(type='PackMonoGAEInputs', keys=['img']),
]
camera_ground_points = 'dair_v2x_i_camera_ground_points.pkl'  # relative to data_root
train_dataloader = dict(dataset=dict(pipeline=train_pipeline,
                                     camera_ground_points=camera_ground_points))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline,
                                   camera_ground_points=camera_ground_points))
test_dataloader = val_dataloader
model = dict(ground_prior='camera_map')

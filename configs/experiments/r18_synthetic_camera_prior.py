# A/B variant of the small config (docs/learning.md): the plane map is a residual on the
# camera ground map -- the calibrated plane refined by the ground points of all training
# annotations of the frame's fixed camera (monogae.ground.camera_prior; the file
# dair_v2x_i_camera_ground_points.pkl that tools/create_data.py writes from the
# training split) -- instead of on the calibrated plane alone, in training and at test
# time.  The plane-map loss then supervises only the cells a frame's own objects refine
# (refined_cells_only): elsewhere the frame's target is the calibrated plane, which
# would pull the map away from the camera's measured ground.
_base_ = ['../monogae_r18_synthetic.py']

ground_map_stride = 16
prior_step = dict(type='GenerateCameraGroundPrior', stride=ground_map_stride)
# the base pipelines with the prior after the last augmentation (before packing)
train_pipeline = _base_.train_pipeline
assert train_pipeline[4]['type'] == 'GenerateGroundPlaneMap', train_pipeline[4]
train_pipeline[4]['refined_cells_only'] = True
train_pipeline.insert(-1, prior_step)
test_pipeline = _base_.test_pipeline
test_pipeline.insert(-1, prior_step)
camera_ground_points = 'dair_v2x_i_camera_ground_points.pkl'  # relative to data_root
train_dataloader = dict(dataset=dict(pipeline=train_pipeline,
                                     camera_ground_points=camera_ground_points))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline,
                                   camera_ground_points=camera_ground_points))
test_dataloader = val_dataloader
model = dict(ground_prior='camera_map')

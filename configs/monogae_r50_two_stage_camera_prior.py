# MonoGAE R50 two-stage (configs/monogae_r50_two_stage.py) with the camera ground prior
# of the small config (docs/learning.md, tenth session, rows CPD): the bottom centres of
# the objects of all training frames of a fixed camera, which tools/create_data.py
# writes per camera (dair_v2x_i_camera_ground_points.pkl beside the info files), give
# each frame's camera ground map (GenerateCameraGroundPrior, after the augmentations;
# a camera without points: its calibrated plane).  The plane map is a residual on it
# (supervised inside the objects' triangles only, refined_cells_only), and the
# ground-plane depth candidates intersect the rays with that map itself
# (ground_depth_map='prior').
_base_ = ['./monogae_r50_two_stage.py']

prior_step = dict(type='GenerateCameraGroundPrior', stride={{_base_.ground_map_stride}})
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
model = dict(ground_prior='camera_map', ground_depth_map='prior')

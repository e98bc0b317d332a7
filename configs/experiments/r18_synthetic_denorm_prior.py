# A/B variant of the small config (docs/learning.md): the default before the tenth
# session -- the plane map is a residual on the frame's calibrated plane (denorm)
# alone, the ground-plane depth candidates sample the predicted plane map, and no
# camera ground prior is generated (rows FL: Car AP3D 20.65 / 17.78 for two training
# seeds against 21.82 / 21.38 for the default).
_base_ = ['../monogae_r18_synthetic.py']

ground_map_stride = 16
train_pipeline = [t for t in _base_.train_pipeline
                  if t['type'] != 'GenerateCameraGroundPrior']
assert train_pipeline[4]['type'] == 'GenerateGroundPlaneMap', train_pipeline[4]
train_pipeline[4].pop('refined_cells_only')
test_pipeline = [t for t in _base_.test_pipeline
                 if t['type'] != 'GenerateCameraGroundPrior']
train_dataloader = dict(dataset=dict(pipeline=train_pipeline, camera_ground_points=None))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline, camera_ground_points=None))
test_dataloader = val_dataloader
model = dict(ground_prior='denorm', ground_depth_map='pred')

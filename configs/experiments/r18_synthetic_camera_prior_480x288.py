# The camera ground prior (r18_synthetic_camera_prior.py) at a 480x288 network input:
# the long-run A/B of docs/learning.md (at 480x288 the projected centre gets precise
# enough for the ground plane's share of the depth error to matter).
_base_ = ['./r18_synthetic_camera_prior.py']

input_size = (480, 288)
train_pipeline = _base_.train_pipeline
assert train_pipeline[2]['type'] == 'ResizeMono3D', train_pipeline[2]
train_pipeline[2]['scale'] = input_size
test_pipeline = _base_.test_pipeline
assert test_pipeline[1]['type'] == 'ResizeMono3D', test_pipeline[1]
test_pipeline[1]['scale'] = input_size
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader

# The small config at a 480x288 network input (its default is 320x192): for long runs.
# At 8000 steps the 320x192 input caps the 2D detection and the projected centre
# (docs/learning.md, long runs: Car AP3D 26.56 / AP2D 74.78 at 320x192 after 8000 steps,
# 37.30 / 85.70 at 480x288 after 7200), while for the 15-minute main job 320x192 learns
# as much in 80 % of the time.
_base_ = ['../monogae_r18_synthetic.py']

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

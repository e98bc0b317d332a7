# A/B (docs/learning.md): the small config + a random translation of the training
# input by up to 4 pixels per axis (RandomShiftMono3D after the resize; the camera
# moves with the image, so the geometry stays exact): a stride-8 token sees each object
# at every alignment instead of one per epoch.
_base_ = ['../monogae_r18_synthetic.py']
train_pipeline = _base_.train_pipeline
assert train_pipeline[2]['type'] == 'ResizeMono3D', train_pipeline[2]
train_pipeline.insert(3, dict(type='RandomShiftMono3D', max_shift=4))
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))

# A/B variant of the small config (docs/learning.md): the camera ground prior
# (r18_synthetic_camera_prior.py) and, in addition, the ground-plane depth candidates of
# both heads sample that prior itself instead of the predicted plane map
# (MonoGAE(ground_depth_map='prior')).  With the true projected centre and height, the
# ray-plane depth on the camera ground map is within 0.22 m (median, 30-60 m) of the
# true depth on the val frames, against 0.76 m on the plane map that the default model
# predicts and 0.86 m on the calibrated plane (work of the tenth session).
_base_ = ['./r18_synthetic_camera_prior.py']

model = dict(ground_depth_map='prior')

# A/B variant of the small config (docs/learning.md): the plane map is a residual on the
# camera ground map as in the default, but the ground-plane depth candidates sample the
# predicted plane map instead of the camera ground map itself (ground_depth_map='pred':
# the default of the fourth to ninth sessions' camera-prior rows CP, F4_CP).
_base_ = ['../monogae_r18_synthetic.py']

model = dict(ground_depth_map='pred')

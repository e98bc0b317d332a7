# A/B variant of the small config (docs/learning.md): the dense proposal head predicts
# on the stride-4 grid (CenterNet / MonoDLE's output stride) instead of the encoder's
# stride-8 tokens: the stride-8 tokens are upsampled and added to a projection of the
# backbone's stride-4 stage, which bypasses the neck.
_base_ = ['../monogae_r18_synthetic.py']

model = dict(
    backbone=dict(out_indices=(0, 1, 2, 3)),
    fine_feature_index=0,
    proposal_head=dict(fine_channels=32))  # half-width ResNet-18: 32 channels at 1/4

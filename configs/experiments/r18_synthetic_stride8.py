# A/B variant of the small config (docs/learning.md): the dense proposal head predicts on
# the visual encoder's stride-8 tokens (the default before the seventh session) instead
# of the stride-4 grid; the backbone's stride-4 stage is not used.
_base_ = ['../monogae_r18_synthetic.py']

model = dict(
    backbone=dict(out_indices=(1, 2, 3)),
    fine_feature_index=None,
    decoder_fine_level=False,  # no stride-4 map to attend to
    proposal_head=dict(fine_channels=None))

# MonoGAE R50 (configs/monogae_r50.py) with the two changes that make short schedules
# learn (docs/learning.md): dense supervision of the visual encoder's stride-8 tokens
# with top-k query selection (DenseProposalHead, in place of the 100 learnable queries)
# and the plane map predicted as a residual on the frame's calibrated plane (denorm,
# also available at test time on a calibrated roadside camera), and the decoder
# refining the selected cells' dense predictions (every attribute a residual on them,
# refine_proposals).  Everything else -- backbone, encoders, ground-guided decoder,
# losses, schedule -- is the paper's.
_base_ = ['./monogae_r50.py']

model = dict(
    bbox_head=dict(refine_proposals=True),
    proposal_head=dict(type='DenseProposalHead', level=0, reg_radius=1,
                       depth_bias_init=30.0),
    ground_prior='denorm')

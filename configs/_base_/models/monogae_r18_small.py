# Small MonoGAE for CPU training (synthetic data, demo): same structure as the paper
# model (_base_/models/monogae_r50.py), smaller sizes: half-width ResNet-18 without
# ImageNet init,
# 128 channels, 4 heads, 2 sampling points, 50 queries, 2/1/2 blocks, no dropout.
_base_ = ['./monogae_r50.py']

embed_dims = 128
num_levels = 4
msda_type = 'MultiScaleDeformableAttention'
msda = dict(type=msda_type, embed_dims=embed_dims, num_heads=4, num_levels=num_levels,
            num_points=2, dropout=0.0)

model = dict(
    num_queries=50,
    backbone=dict(
        depth=18,
        base_channels=32,  # half-width ResNet-18: ~2x faster CPU training steps
        frozen_stages=-1,
        norm_cfg=dict(type='BN', requires_grad=True),
        norm_eval=False,
        init_cfg=None),
    neck=dict(in_channels=[64, 128, 256], out_channels=embed_dims),
    positional_encoding=dict(num_feats=embed_dims // 2),
    ground_module=dict(
        in_channels=embed_dims,
        embed_dims=embed_dims,
        num_convs=1,
        encoder=dict(
            num_layers=1,
            layer_cfg=dict(
                self_attn_cfg=dict(embed_dims=embed_dims, num_heads=4, dropout=0.0),
                ffn_cfg=dict(embed_dims=embed_dims, feedforward_channels=256,
                             ffn_drop=0.0))),
        positional_encoding=dict(num_feats=embed_dims // 2)),
    encoder=dict(
        num_layers=2,
        layer_cfg=dict(
            self_attn_cfg=msda,
            ffn_cfg=dict(embed_dims=embed_dims, feedforward_channels=256, ffn_drop=0.0))),
    decoder=dict(
        num_layers=2,
        layer_cfg=dict(
            ground_attn_cfg=dict(embed_dims=embed_dims, num_heads=4, proj_drop=0.0),
            self_attn_cfg=dict(embed_dims=embed_dims, num_heads=4, dropout=0.0),
            # the same attention with value_proj moved behind the sampling (exact; its
            # 50 queries sample 2000 points of 5115 keys, which then need no
            # projection: one decoder cross-attention 24 -> 9 ms forward + backward on
            # one thread, a training step -3.6 % at two threads, docs/learning.md)
            cross_attn_cfg=dict(msda, type='FastMultiScaleDeformableAttention',
                                project_after_sampling=True),
            ffn_cfg=dict(embed_dims=embed_dims, feedforward_channels=256, ffn_drop=0.0))),
    test_cfg=dict(max_per_img=50, score_thr=0.05))

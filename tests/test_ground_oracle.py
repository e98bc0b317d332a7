"""The ground-plane depth oracle (monogae.evaluation.ground_oracle, tools/ground_oracle.py):
exact on flat ground, the refined maps help on the synthetic non-flat ground, bad input."""
import numpy as np
import pytest

from monogae.evaluation.ground_oracle import format_ground_oracle, ground_depth_oracle

K = np.array([[500., 0, 240, 0], [0, 500., 135, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def _flat_frame(idx=0, height=6.0, pitch_deg=12.0, n=5, seed=0):
    """A frame whose objects stand on the calibrated plane (pitched camera)."""
    from monogae.ground import pose_to_plane
    plane = pose_to_plane(height, pitch_deg, 0.0, degrees=True)
    rng = np.random.default_rng(seed)
    inst = []
    n_, d = plane[:3], plane[3]
    for j in range(n):
        x, z = rng.uniform(-6, 6), rng.uniform(12, 30)
        y = -(d + n_[0] * x + n_[2] * z) / n_[1]  # on the plane
        l, h, w = 4.2, 1.5, 1.8
        grav = np.array([x, y - h / 2, z])  # mmdet3d's gravity centre
        uvw = K[:3, :3] @ grav
        c2d = uvw[:2] / uvw[2]
        inst.append(dict(bbox_3d=[x, y, z, l, h, w, rng.uniform(-3, 3)], bbox_label_3d=0,
                         bbox=[c2d[0] - 40, c2d[1] - 30, c2d[0] + 40, c2d[1] + 30],
                         center_2d=c2d.tolist(), occluded=0, truncated=0.0))
    return dict(sample_idx=idx, denorm=plane.tolist(), instances=inst,
                images=dict(CAM2=dict(cam2img=K.tolist(), height=270, width=480)))


def test_calibrated_plane_is_exact_on_flat_ground():
    res = ground_depth_oracle([_flat_frame(0), _flat_frame(1, seed=1)],
                              [_flat_frame(2, seed=2)], noise_px=(0.0, 3.0))
    assert res['num_objects'] == 10
    rows = {(r['source'], r['noise_px']): r for r in res['rows']}
    exact = rows[('calibrated', 0.0)]
    # exact: the gravity centre is -n_y h / 2 above the pitched plane
    assert exact['depth_err_median'] < 1e-6 and exact['frac_iou'] == 1.0
    assert ('refined (camera mean)', 0.0) in rows  # same camera in the training frames
    assert rows[('calibrated', 3.0)]['depth_err_median'] > exact['depth_err_median']
    assert 'calibrated' in format_ground_oracle(res)


def test_refined_maps_beat_the_calibrated_plane_on_non_flat_synthetic_ground(tmp_path):
    from test_visualization_ground_aligned import make_val_split
    val, _ = make_val_split(str(tmp_path), frames=12, seed=5)
    res = ground_depth_oracle(val['data_list'], difficulty='all', noise_px=(0.0, ))
    rows = {r['source']: r for r in res['rows']}
    assert res['num_objects'] > 20
    assert 'refined (camera mean)' not in rows  # no training frames given
    assert rows['refined (own)']['depth_err_median'] < rows['calibrated']['depth_err_median']
    assert rows['refined (own)']['frac_iou'] > rows['calibrated']['frac_iou']


def test_bad_input_names_the_frame():
    f = _flat_frame(7)
    del f['denorm']
    with pytest.raises(KeyError, match='frame 7.*denorm'):
        ground_depth_oracle([f])
    f = _flat_frame(8)
    f['instances'][0]['bbox_3d'][2] = float('nan')
    with pytest.raises(ValueError, match='frame 8: non-finite bbox_3d'):
        ground_depth_oracle([f])
    with pytest.raises(ValueError, match='difficulty'):
        ground_depth_oracle([_flat_frame()], difficulty='medium')


def test_camera_medians_and_model_maps(tmp_path):
    """The per-camera medians are computed from the training frames, and a model's maps
    are sampled in the network input's pixels (info pixels x scale_factor): the frames'
    own refined maps given as 'model' maps at scale (1, 1) reproduce the 'refined (own)'
    row; at scale (1, 1.5) they are sampled elsewhere."""
    from test_visualization_ground_aligned import make_val_split

    from monogae.evaluation.ground_oracle import _frame, _refined
    val, _ = make_val_split(str(tmp_path), frames=12, seed=5)
    frames = val['data_list']
    maps = {}
    for k, info in enumerate(frames):
        cam, plane, hw, boxes = _frame(info, str(k))
        own = _refined(cam, plane, hw, boxes, 16)
        maps[info.get('sample_idx', k)] = (own, (1.0, 1.5), 16)
    res = ground_depth_oracle(frames[6:], frames[:6], difficulty='all', noise_px=(0.0, ),
                              model_maps={k: v for k, v in maps.items()})
    rows = {r['source']: r for r in res['rows']}
    for name in ('refined (camera mean)', 'refined (camera median)',
                 'refined cells (camera median)'):
        assert name in rows
    assert rows['predicted map (model)']['depth_err_median'] != \
        rows['refined (own)']['depth_err_median']  # sampled at 1.5 v: another plane
    exact = {k: (m, (1.0, 1.0), 16) for k, (m, _, _) in maps.items()}
    res = ground_depth_oracle(frames[6:], frames[:6], difficulty='all', noise_px=(0.0, ),
                              model_maps=exact)
    rows = {r['source']: r for r in res['rows']}
    assert rows['predicted map (model)'] == dict(rows['refined (own)'],
                                                 source='predicted map (model)')
    with pytest.raises(KeyError, match='no predicted plane map'):
        ground_depth_oracle(frames[6:], frames[:6], model_maps={})

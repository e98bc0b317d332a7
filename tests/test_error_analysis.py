"""Error analysis (issue 13): matching, per-bin statistics, the oracle table and
tools/analyze_errors.py end to end."""
import importlib.util
import json
import math
import os.path as osp

import numpy as np
import pytest
import torch

from monogae.evaluation.error_analysis import (AnalysisProtocol, analyze, candidate_annos,
                                               depth_candidate_names,
                                               format_error_tables,
                                               format_oracle_table,
                                               heading_errors_deg, match_frame,
                                               match_frames,
                                               oracle_annos, prediction_record,
                                               prepare_annos, protocol_from_metric,
                                               matched_only_annos, ranking_annos,
                                               auroc, true_positive_breakdown,
                                               ground_depth_sensitivity)
from monogae.evaluation.info_io import project_boxes_2d
from monogae.evaluation.metrics import RoadsideKittiMetric
from test_eval_info_io import (CLASSES, K, IMG, gt_as_predictions,
                               make_frames, write_info)

ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))


def annos(names, bbox=None, boxes3d=None, score=None, **extra):
    """Annos of one frame from names, 2D boxes and/or 3D boxes (bottom centre)."""
    n = len(names)
    b3 = np.zeros((n, 7)) if boxes3d is None else np.asarray(boxes3d, float).reshape(n, 7)
    b2 = project_boxes_2d(b3, K, IMG) if bbox is None else np.asarray(bbox, float)
    out = dict(name=np.array(names, dtype=str), truncated=np.zeros(n), occluded=np.zeros(n),
               alpha=b3[:, 6] - np.arctan2(b3[:, 0], b3[:, 2]), bbox=b2.reshape(n, 4),
               dimensions=b3[:, 3:6], location=b3[:, :3], rotation_y=b3[:, 6],
               score=np.zeros(n) if score is None else np.asarray(score, float))
    out.update(extra)
    return out


# ---------------------------------------------------------------------- matching
def test_match_greedy_by_score_per_class_and_iou_threshold():
    box = lambda x1, x2: [x1, 0, x2, 10]  # noqa: E731  (IoU = 1D overlap ratio)
    gt = annos(['Car', 'Car', 'Pedestrian'],
               bbox=[box(0, 100), box(0, 700 / 6), box(200, 300)])
    # d0 (score .6): IoU .9 with car 0, .77 with car 1; d1 (.9): .7 with car 0, .6 with
    # car 1; d2 a Pedestrian exactly on car 0; d3 a Pedestrian with IoU .5 exactly
    dt = annos(['Car', 'Car', 'Pedestrian', 'Pedestrian'],
               bbox=[box(0, 90), box(0, 70), box(0, 100), box(200, 250)],
               score=[0.6, 0.9, 0.95, 0.5])
    m = match_frame(gt, dt, CLASSES, 0.5)
    # by score: d1 first takes its best (car 0), d0 gets car 1; by list order d0 would
    # have taken car 0
    assert m.tolist() == [1, 0, -1, 2]
    assert match_frame(gt, dt, CLASSES, 0.51).tolist() == [1, 0, -1, -1]
    assert match_frame(gt, dt, ['Car'], 0.5).tolist() == [1, 0, -1, -1]
    # names are compared case-insensitively; no GT / no detections
    dt_lc = dict(dt, name=np.char.lower(dt['name']))
    assert match_frame(gt, dt_lc, CLASSES).tolist() == [1, 0, -1, 2]
    empty = annos([], bbox=np.zeros((0, 4)))
    assert match_frame(empty, dt, CLASSES).tolist() == [-1] * 4
    assert match_frame(gt, empty, CLASSES).tolist() == []


# -------------------------------------------------------------------- statistics
def test_heading_error_modulo_180():
    e, e180 = heading_errors_deg(np.array([math.pi - 0.1, 0.2, -3.1, math.pi]),
                                 np.array([0.0, 0.0, 3.1, 0.0]))
    np.testing.assert_allclose(e, np.degrees([math.pi - 0.1, 0.2, 2 * math.pi - 6.2,
                                              math.pi]), atol=1e-9)
    np.testing.assert_allclose(e180, np.degrees([0.1, 0.2, 2 * math.pi - 6.2, 0.0]),
                               atol=1e-9)


def _stats_case():
    """Four matched cars, one per distance bin, one unmatched GT car (30-60) and one
    unmatched prediction (> 90); known depth / size / heading errors."""
    y, (l, h, w) = 5.0, (4.0, 1.5, 1.8)
    zs, xs = [20.0, 45.0, 45.0, 75.0, 120.0], [0.0, 0.0, 8.0, 0.0, 0.0]
    ry = 0.3
    gt3 = np.array([[x, y, z, l, h, w, ry] for x, z in zip(xs, zs)])
    gt = annos(['Car'] * 5, boxes3d=gt3)
    dz = np.array([1.0, -2.0, 3.0, 4.0])
    dry = np.array([0.2, math.pi - 0.1, 0.2, -(math.pi - 0.3)])
    keep = [0, 1, 3, 4]
    p3 = gt3[keep].copy()
    p3[:, 2] += dz
    p3[:, 3] += 0.5
    p3[:, 6] = np.asarray(ry + dry + math.pi) % (2 * math.pi) - math.pi
    fp = np.array([[-30.0, y, 95.0, l, h, w, 0.0]])
    p3 = np.concatenate([p3, fp])
    bbox = np.concatenate([gt['bbox'][keep], project_boxes_2d(fp, K, IMG)])
    dt = annos(['Car'] * 5, bbox=bbox, boxes3d=p3, score=[0.9, 0.8, 0.7, 0.6, 0.5],
               depth_direct=p3[:, 2].copy(), depth_ground=np.r_[gt3[keep, 2] + 0.5, 90.0],
               depth_log_var=np.zeros(5))
    return gt, dt, gt3, p3, dz


def test_statistics_per_distance_bin():
    gt, dt, gt3, p3, dz = _stats_case()
    res = analyze([gt], [dt], [K], CLASSES, oracle=False)
    assert res['bin_labels'] == ['0-30', '30-60', '60-90', '>90', 'all']
    assert res['depth_candidates'] == ['depth_direct', 'depth_ground']
    car = res['errors']['Car']
    counts = [(car[b]['n_gt'], car[b]['n_matched'], car[b]['n_unmatched_gt'],
               car[b]['n_unmatched_pred']) for b in res['bin_labels']]
    assert counts == [(1, 1, 0, 0), (2, 1, 1, 0), (1, 1, 0, 0), (1, 1, 0, 1), (5, 4, 1, 1)]
    assert car['30-60']['recall'] == 0.5 and car['all']['recall'] == 0.8
    assert car['0-30']['recall'] == 1.0
    for b, e in zip(('0-30', '30-60', '60-90', '>90'), dz):
        s = car[b]
        z_gt = gt3[[0, 1, 3, 4]][['0-30', '30-60', '60-90', '>90'].index(b), 2]
        assert s['depth_abs_median_m'] == pytest.approx(abs(e))
        assert s['depth_bias_median_m'] == pytest.approx(e)
        assert s['depth_rel_median_pct'] == pytest.approx(100 * abs(e) / z_gt)
        assert s['size_abs_median_m'] == pytest.approx(dict(l=0.5, h=0.0, w=0.0))
        assert s['size_rel_median_pct'] == pytest.approx(100 * 0.5 / 4.0 / 3)
        # candidates: depth_direct is the final depth, depth_ground is GT + 0.5
        assert s['candidates']['depth_direct']['abs_median_m'] == pytest.approx(abs(e))
        assert s['candidates']['depth_ground']['abs_median_m'] == pytest.approx(0.5)
        assert s['candidates']['depth_ground']['bias_median_m'] == pytest.approx(0.5)
        # the centre moves along z only (x = 0): v = fy y_gc / z + cy
        y_gc = 5.0 - 0.75
        du = 1000.0 * y_gc * abs(1 / (z_gt + e) - 1 / z_gt)
        assert s['center_median_px'] == pytest.approx(du, rel=1e-6)
        # ... all of it along v (x = 0 keeps u at the principal point)
        assert s['center_v_median_px'] == pytest.approx(du, rel=1e-6)
        assert s['center_u_median_px'] == pytest.approx(0, abs=1e-6)
        # signed: a farther prediction projects higher (smaller v) below the horizon
        dv = 1000.0 * y_gc * (1 / (z_gt + e) - 1 / z_gt)
        assert s['center_v_bias_median_px'] == pytest.approx(dv, rel=1e-6)
        assert s['center_u_bias_median_px'] == pytest.approx(0, abs=1e-6)
        assert s['size_bias_median_m'] == pytest.approx(dict(l=0.5, h=0.0, w=0.0))
    heading = {b: (car[b]['heading_median_deg'], car[b]['heading_mod180_median_deg'])
               for b in res['bin_labels']}
    d = math.degrees
    assert heading['0-30'] == pytest.approx((d(0.2), d(0.2)))
    assert heading['30-60'] == pytest.approx((d(math.pi - 0.1), d(0.1)))
    assert heading['>90'] == pytest.approx((d(math.pi - 0.3), d(0.3)))
    all_ = car['all']
    assert all_['depth_abs_median_m'] == pytest.approx(2.5)
    assert all_['depth_bias_median_m'] == pytest.approx(2.0)  # median of 1, -2, 3, 4
    assert all_['heading_median_deg'] == pytest.approx((d(0.2) + d(math.pi - 0.3)) / 2)
    assert all_['heading_gt30_frac'] == 0.5 and all_['heading_mod180_gt30_frac'] == 0.0
    assert all_['heading_mod180_median_deg'] == pytest.approx(d(0.2))
    # classes without GT: counts 0, medians None
    ped = res['errors']['Pedestrian']['all']
    assert ped['n_gt'] == 0 and ped['recall'] is None and ped['depth_abs_median_m'] is None
    text = format_error_tables(res)
    assert 'depth_ground' in text and 'recall' in text and '%180' in text
    json.dumps(res)  # JSON-ready (None for NaN)


def test_statistics_level_and_candidate_names():
    gt, dt, *_ = _stats_case()
    gt['occluded'] = np.array([2.0, 0, 0, 0, 0])  # the 20 m car is heavily occluded
    from monogae.evaluation.kitti_ap import KITTI_DIFFICULTIES
    res = analyze([gt], [dt], [K], CLASSES,
                  AnalysisProtocol(stats_level=KITTI_DIFFICULTIES[1]), oracle=False)
    car = res['errors']['Car']
    assert res['stats_level'] == 'moderate'
    # moderate: occlusion <= 1 and 2D height > 25 px
    valid = (gt['occluded'] <= 1) & (gt['bbox'][:, 3] - gt['bbox'][:, 1] > 25)
    assert not valid[0] and valid[1]
    assert car['0-30']['n_gt'] == 0 and car['all']['n_gt'] == int(valid.sum())
    # the prediction matched to the ignored car is no unmatched prediction either
    assert car['0-30']['n_unmatched_pred'] == 0
    assert car['>90']['n_unmatched_pred'] == 1
    assert depth_candidate_names(['depth_log_var', 'depth_b', 'depth_a', 'bboxes_3d',
                                  'query_index']) == ['depth_a', 'depth_b']


def test_protocol_from_metric():
    from monogae.evaluation.metrics import Rope3DMetric
    m = RoadsideKittiMetric('info.pkl', iou_thresholds=[
        dict(Car=0.7, Pedestrian=0.5, Cyclist=0.5), dict(Car=0.5, Pedestrian=0.25,
                                                         Cyclist=0.25)],
        difficulty_mode='overall', max_distance=80.0)
    p = protocol_from_metric(m, match_iou=0.6)
    assert p.iou_thresholds == dict(Car=0.7, Pedestrian=0.5, Cyclist=0.5)
    assert p.level.name == 'overall' and p.max_distance == 80.0 and p.match_iou == 0.6
    assert p.similar_classes is None and not p.drop_unmapped_gt
    p = protocol_from_metric(RoadsideKittiMetric('info.pkl'))
    assert p.level.name == 'moderate' and p.iou_thresholds['Car'] == 0.5
    r = protocol_from_metric(Rope3DMetric('info.pkl', iou_thresholds=[0.5, 0.7]))
    assert r.iou_thresholds == dict(Car=0.5, Big_Vehicle=0.5, Cyclist=0.5, Pedestrian=0.5)
    assert r.similar_classes == {} and r.drop_unmapped_gt and r.level.name == 'overall'
    assert r.classes == ['Car', 'Big_Vehicle', 'Cyclist', 'Pedestrian']


# ------------------------------------------------------------------------ oracle
def test_oracle_fields_move_the_box_as_documented():
    y, (l, h, w) = 5.0, (4.0, 1.5, 1.8)
    g3 = np.array([[2.0, y, 30.0, l, h, w, 0.4]])
    gt = annos(['Car'], boxes3d=g3)
    p3 = g3.copy()
    p3[0, 0] += 1.0         # centre off (same depth)
    p3[0, 3:6] += (0.3, 0.4, 0.2)
    p3[0, 1] += 0.2         # bottom moves with the larger h: gravity centre kept
    p3[0, 6] = 0.9
    dt = annos(['Car'], bbox=gt['bbox'], boxes3d=p3, score=[0.9])
    m = [np.array([0])]
    allo = oracle_annos([gt], [dt], m, [K], ('depth', 'center', 'size', 'heading'))[0]
    np.testing.assert_allclose(allo['location'], g3[:, :3], atol=1e-9)
    np.testing.assert_allclose(allo['dimensions'], g3[:, 3:6], atol=1e-12)
    assert allo['rotation_y'][0] == pytest.approx(0.4)
    # the centre oracle keeps the (already right) depth: GT gravity centre; alpha kept
    c = oracle_annos([gt], [dt], m, [K], ('center', ))[0]
    gc_gt = g3[0, :3] - [0, h / 2, 0]
    np.testing.assert_allclose(c['location'][0] - [0, p3[0, 4] / 2, 0], gc_gt, atol=1e-9)
    alpha = 0.9 - math.atan2(p3[0, 0], p3[0, 2])
    assert c['rotation_y'][0] == pytest.approx(alpha + math.atan2(2.0, 30.0))
    # the depth oracle changes nothing here (the depth is right)
    dd = oracle_annos([gt], [dt], m, [K], ('depth', ))[0]
    np.testing.assert_allclose(dd['location'], p3[:, :3], atol=1e-9)
    # size: the gravity centre stays, the bottom follows the GT height
    s = oracle_annos([gt], [dt], m, [K], ('size', ))[0]
    assert s['location'][0, 1] == pytest.approx(p3[0, 1] - p3[0, 4] / 2 + h / 2)
    hd = oracle_annos([gt], [dt], m, [K], ('heading', ))[0]
    assert hd['rotation_y'][0] == pytest.approx(0.4)
    np.testing.assert_allclose(hd['location'], p3[:, :3])
    # unmatched predictions and the input stay unchanged
    un = oracle_annos([gt], [dt], [np.array([-1])], [K], ('depth', 'center'))[0]
    np.testing.assert_array_equal(un['location'], p3[:, :3])
    np.testing.assert_array_equal(dt['location'], p3[:, :3])
    with pytest.raises(ValueError, match='unknown oracle'):
        oracle_annos([gt], [dt], m, [K], ('scale', ))


@pytest.fixture(scope='module')
def depth_perturbed(tmp_path_factory):
    """45 frames (>= 40 GT per class, so R40 can reach 100) and predictions that are
    the GT moved 15 % farther along their rays, with depth candidates."""
    frames = make_frames(45, CLASSES)
    path = write_info(tmp_path_factory.mktemp('ea') / 'info.pkl', frames, CLASSES)
    samples = gt_as_predictions(frames, CLASSES)
    for s in samples:
        b = s['pred_instances_3d']['bboxes_3d'].tensor
        gc = b[:, :3].clone()
        gc[:, 1] -= b[:, 4] / 2
        gc *= 1.15
        gc[:, 1] += b[:, 4] / 2
        b[:, :3] = gc
        s['pred_instances_3d']['depth_direct'] = b[:, 2].clone()
        s['pred_instances_3d']['depth_ground'] = b[:, 2] / 1.15
        s['pred_instances_3d']['depth_log_var'] = b[:, 2] * 0
    return path, samples


def test_oracle_depth_perturbed_predictions(depth_perturbed):
    path, samples = depth_perturbed
    records = [prediction_record(s) for s in samples]
    assert sorted(records[0]['candidates']) == ['depth_direct', 'depth_ground']
    protocol = AnalysisProtocol()
    inp = prepare_annos(records, path, protocol)
    res = analyze(inp.gts, inp.dts, inp.cam2imgs, inp.classes, protocol, inp.names)
    rows = res['oracle']['rows']
    assert res['oracle']['metric'] == 'AP3D_R40_moderate'
    assert res['oracle']['iou_3d'] == dict(Car=0.5, Pedestrian=0.25, Cyclist=0.25)
    assert res['oracle']['n_matched'] == dict(Car=45, Pedestrian=45, Cyclist=45)
    for cls in CLASSES:
        assert rows['depth'][cls]['AP3D'] == pytest.approx(rows['all'][cls]['AP3D'])
        assert rows['depth'][cls]['AP3D'] == pytest.approx(100.0)
        assert rows['depth'][cls]['APBEV'] == pytest.approx(100.0)
        assert rows['none'][cls]['AP3D'] < 90.0
        for row in ('center', 'size', 'heading'):  # depth stays wrong
            assert rows[row][cls]['AP3D'] < 90.0
    # 'none' is the metric's own AP3D|R40 moderate
    metric = RoadsideKittiMetric(path)
    metric.dataset_meta = dict(classes=list(CLASSES))
    for s in samples:
        metric.process({}, [s])
    ap = metric.evaluate(len(samples))
    for cls, thr in (('Car', 0.5), ('Pedestrian', 0.25), ('Cyclist', 0.25)):
        key = f'Roadside/{cls}/AP3D_R40_moderate@{thr:.2f}'
        assert rows['none'][cls]['AP3D'] == pytest.approx(ap[key])
    car = res['errors']['Car']['all']
    assert car['depth_rel_median_pct'] == pytest.approx(15.0, abs=1e-4)
    assert car['candidates']['depth_ground']['abs_median_m'] == pytest.approx(0, abs=1e-4)
    assert car['center_median_px'] == pytest.approx(0, abs=1e-3)
    assert car['heading_median_deg'] == pytest.approx(0, abs=1e-3)
    # without GT: the ground candidate is the true depth here, the direct one is the
    # model's own depth (the boxes are moved along their rays, all of them)
    cand = res['candidate_ap']
    assert sorted(cand) == ['depth_direct', 'depth_ground']
    for cls in CLASSES:
        assert cand['depth_ground'][cls]['AP3D'] == pytest.approx(100.0)
        assert cand['depth_direct'][cls]['AP3D'] == pytest.approx(rows['none'][cls]['AP3D'])
    moved = candidate_annos(inp.dts, inp.cam2imgs, 'depth_ground')
    # the boxes sit at the candidate's depth (K without translation: w = z)
    np.testing.assert_allclose(moved[0]['location'][:, 2], inp.dts[0]['depth_ground'],
                               rtol=1e-6)
    np.testing.assert_allclose(moved[0]['alpha'], inp.dts[0]['alpha'], atol=1e-6)
    with pytest.raises(KeyError, match='depth_corners'):
        candidate_annos(inp.dts, inp.cam2imgs, 'depth_corners')
    text = format_oracle_table(res)
    assert 'projected centre' in text and 'AP3D' in text and 'moderate' in text
    assert 'depth := ground' in text


def test_ranking_oracle_and_true_positives(tmp_path):
    """The predictions of half the frames exact but scored low, of the others 15 % too
    far (3D IoU < 0.5) and scored high: the oracle ranking puts the exact ones first
    (R40 AP = the recall of the exact half, about 50), the model's ranking scores less;
    the count of true positives is the exact half; the boxes are not touched."""
    frames = make_frames(45, CLASSES)
    path = write_info(tmp_path / 'info.pkl', frames, CLASSES)
    samples = gt_as_predictions(frames, CLASSES)
    for i, s in enumerate(samples):  # the even frames' predictions too far
        p = s['pred_instances_3d']
        b = p['bboxes_3d'].tensor
        far = torch.full((len(b), ), i % 2 == 0)
        gc = b[:, :3].clone()
        gc[:, 1] -= b[:, 4] / 2
        gc[far] *= 1.15
        gc[:, 1] += b[:, 4] / 2
        b[:, :3] = gc
        p['scores_3d'] = torch.where(far, 0.9, 0.3) + 0.001 * torch.rand(
            len(b), generator=torch.Generator().manual_seed(i))
        s['pred_instances']['scores'] = p['scores_3d'].clone()
    records = [prediction_record(s) for s in samples]
    protocol = AnalysisProtocol()
    inp = prepare_annos(records, path, protocol)
    res = analyze(inp.gts, inp.dts, inp.cam2imgs, inp.classes, protocol, inp.names)
    rows, tp = res['oracle']['rows'], res['oracle']['true_positives']
    assert res['oracle']['replaced']['ranking'] == ['score']
    for cls in CLASSES:
        n = res['oracle']['n_matched'][cls]
        exact = sum(1 for r in records[1::2] for lab in r['labels_3d']
                    if CLASSES[lab] == cls)
        assert tp[cls]['matched'] == n and tp[cls]['iou_ok'] == exact
        assert rows['ranking'][cls]['AP3D'] > rows['none'][cls]['AP3D'] + 10
        assert rows['ranking'][cls]['AP3D'] == pytest.approx(
            100.0 * tp[cls]['iou_ok'] / n, abs=5.0)
    ranked = ranking_annos(inp.gts, inp.dts, match_frames(inp.gts, inp.dts, inp.classes))
    np.testing.assert_array_equal(ranked[0]['location'], inp.dts[0]['location'])
    assert ranked[0]['score'].min() > 1.0  # every prediction matched here
    text = format_oracle_table(res)
    assert 'ranking by 3D IoU' in text and 'above the threshold' in text
    assert 'unmatched removed' in text
    # the breakdown: the exact half are in the first depth-error bin, all of them count
    br = res['oracle']['true_positive_breakdown']
    for cls in CLASSES:
        first = br[cls]['by_depth_error'][0]
        assert first['iou_ok'] == tp[cls]['iou_ok'] == first['n']
        assert br[cls]['auroc']['score'] == 0.0  # the far half scored higher
        assert br[cls]['auroc']['depth_error'] == 1.0
    assert 'What a matched prediction needs to count' in text


def test_box_edge_errors_per_bin():
    """The 2D boxes' edge errors: median absolute error of each edge and the bottom
    edge's signed bias, per distance bin, from predictions whose 2D boxes are the GT's
    moved by known offsets."""
    gt, dt, gt3, p3, dz = _stats_case()
    off = np.array([[1.0, -2.0, 3.0, -4.0], [2.0, 0.5, -1.0, 1.5], [0.0, 0.0, 0.0, 0.0],
                    [-3.0, 1.0, 1.0, 2.5]])
    dt['bbox'] = dt['bbox'].copy()
    dt['bbox'][:4] = gt['bbox'][[0, 1, 3, 4]] + off  # the matches are unchanged
    res = analyze([gt], [dt], [K], CLASSES, oracle=False)
    car = res['errors']['Car']
    for b, o in zip(('0-30', '30-60', '60-90', '>90'), off):
        e = car[b]['box2d_edge_abs_median_px']
        assert [e[k] for k in ('left', 'top', 'right', 'bottom')] == pytest.approx(
            np.abs(o).tolist())
        assert car[b]['box2d_bottom_bias_median_px'] == pytest.approx(o[3])
    assert car['all']['box2d_bottom_bias_median_px'] == pytest.approx(
        np.median(off[:, 3]))
    assert car['all']['box2d_edge_abs_median_px']['left'] == pytest.approx(1.5)
    assert res['errors']['Pedestrian']['all']['box2d_edge_abs_median_px']['left'] is None
    text = format_error_tables(res)
    assert '2D box edges' in text and 'bottom bias' in text


def test_ground_depth_sensitivity_of_a_level_camera():
    """Level camera at height H over flat ground (plane (0, -1, 0, H)): the gravity
    centres lie at H - h / 2 below it, z = f (H - h / 2) / (v - cy), so dz/dv =
    -z^2 / (f (H - h / 2)) and dz/dh = -z / (2 (H - h / 2)); a tilted plane gives the
    same depth as its own ray intersection; a ray above the horizon gives NaN."""
    H, h = 6.0, 1.5
    f, cy = K[1, 1], K[1, 2]
    zs = np.array([20.0, 45.0, 90.0])
    uv = np.stack([np.full(3, K[0, 2]), cy + f * (H - h / 2) / zs], 1)
    z, dz_dv, dz_dh = ground_depth_sensitivity(uv, np.full(3, h), K,
                                               np.array([0.0, -1.0, 0.0, H]))
    np.testing.assert_allclose(z, zs, rtol=1e-9)
    np.testing.assert_allclose(dz_dv, -zs ** 2 / (f * (H - h / 2)), rtol=2e-3)
    np.testing.assert_allclose(dz_dh, -zs / (2 * (H - h / 2)), rtol=1e-6)
    # an unnormalised plane is the same plane
    z2, _, _ = ground_depth_sensitivity(uv, np.full(3, h), K,
                                        np.array([0.0, -2.0, 0.0, 2 * H]))
    np.testing.assert_allclose(z2, zs, rtol=1e-9)
    z3, dv3, _ = ground_depth_sensitivity(np.array([[K[0, 2], cy - 10.0]]), np.array([h]),
                                          K, np.array([0.0, -1.0, 0.0, H]))
    assert np.isnan(z3[0]) and np.isnan(dv3[0])


def test_depth_budget_splits_the_ground_depth_error():
    """Predictions at the true gravity centres (no v error) with heights 0.1 m too large
    and a ground candidate that is off by the height's part plus 0.2 m: the budget
    gives v = 0, h = |dz/dh| 0.1, rest = 0.2, calib = 0 (flat ground); without planes
    there is no budget."""
    H, (l, h, w) = 5.0, (4.0, 1.5, 1.8)
    zs = np.array([20.0, 45.0, 75.0])
    gt3 = np.array([[0.0, H, z, l, h, w, 0.3] for z in zs])
    p3 = gt3.copy()
    p3[:, 4] += 0.1
    p3[:, 1] += 0.05  # the gravity centre stays where it was
    dz_dh = -zs / (2 * (H - h / 2))
    gt = annos(['Car'] * 3, boxes3d=gt3)
    dt = annos(['Car'] * 3, bbox=gt['bbox'], boxes3d=p3, score=[0.9, 0.8, 0.7],
               depth_ground=zs + dz_dh * 0.1 + 0.2)
    plane = np.array([0.0, -1.0, 0.0, H])
    res = analyze([gt], [dt], [K], CLASSES, oracle=False, planes=[plane])
    for lab, z, s in zip(('0-30', '30-60', '60-90'), zs, dz_dh):
        b = res['errors']['Car'][lab]['depth_budget']
        assert b['n'] == 1
        assert b['v_part_m'] == pytest.approx(0.0, abs=1e-6)
        assert b['h_part_m'] == pytest.approx(abs(s) * 0.1, rel=1e-4)
        assert b['ground_m'] == pytest.approx(abs(s * 0.1 + 0.2), rel=1e-6)
        assert b['ground_rest_m'] == pytest.approx(0.2, abs=1e-4)
        assert b['plane_m'] == pytest.approx(0.0, abs=1e-6)
    assert 'Depth error budget' in format_error_tables(res)
    bare = analyze([gt], [dt], [K], CLASSES, oracle=False)
    assert bare['errors']['Car']['all']['depth_budget']['n'] == 0
    assert 'Depth error budget' not in format_error_tables(bare)


def test_auroc():
    assert auroc(np.array([0.9, 0.1, 0.5]), np.array([True, False, True])) == 1.0
    assert auroc(np.array([0.1, 0.9]), np.array([True, False])) == 0.0
    assert auroc(np.array([0.3, 0.3]), np.array([True, False])) == 0.5  # a tie: half
    # 2 positives, 2 negatives: pairs (0.8>0.6, 0.8>0.2, 0.4<0.6, 0.4>0.2) -> 3 of 4
    assert auroc(np.array([0.8, 0.4, 0.6, 0.2]),
                 np.array([True, True, False, False])) == pytest.approx(0.75)
    assert auroc(np.array([0.5, 0.6]), np.array([True, True])) is None
    assert auroc(np.zeros(0), np.zeros(0, bool)) is None
    with pytest.raises(ValueError, match='non-finite'):
        auroc(np.array([np.nan, 0.5]), np.array([True, False]))


def test_true_positive_breakdown_by_depth_error():
    """Exact boxes moved along z by 0.1, 0.5 and 2.0 m (car: width 1.8 m along z at
    ry = 0): 3D IoU 0.89, 0.57 and 0, in the depth-error bins 0-0.3, 0.3-0.6 and 1.5-3;
    the farthest scored highest, so the score sorts them backwards (AUROC 0) and the
    true depth error exactly (1)."""
    l, h, w = 4.0, 1.5, 1.8
    gt3 = np.array([[x, 5.0, 40.0, l, h, w, 0.0] for x in (-12.0, 0.0, 12.0)])
    p3 = gt3.copy()
    p3[:, 2] += [0.1, 0.5, 2.0]
    gt = annos(['Car'] * 3, boxes3d=gt3)
    dt = annos(['Car'] * 3, boxes3d=p3, score=[0.2, 0.3, 0.9])
    matches = match_frames([gt], [dt], CLASSES)
    assert matches[0].tolist() == [0, 1, 2]
    br = true_positive_breakdown([gt], [dt], matches, CLASSES,
                                 dict(Car=0.5, Pedestrian=0.25, Cyclist=0.25))
    rows = br['Car']['by_depth_error']
    assert [(r['lo'], r['hi']) for r in rows][-1] == (3.0, None)
    assert [r['n'] for r in rows] == [1, 1, 0, 0, 1, 0]
    assert [r['iou_ok'] for r in rows] == [1, 1, 0, 0, 0, 0]
    assert [r['fraction'] for r in rows] == [1.0, 1.0, None, None, 0.0, None]
    assert br['Car']['auroc'] == dict(score=0.0, depth_error=1.0)
    assert br['Pedestrian']['auroc'] == dict(score=None, depth_error=None)
    # at a 3D IoU threshold of 0.7 only the 0.1-m box counts
    br7 = true_positive_breakdown([gt], [dt], matches, ['Car'], dict(Car=0.7))
    assert [r['iou_ok'] for r in br7['Car']['by_depth_error']] == [1, 0, 0, 0, 0, 0]


def test_unmatched_removed_oracle(tmp_path):
    """Exact predictions scored below 0.45 plus, in every frame, a false positive (a Car)
    far from any GT scored 0.9: the model's AP is lowered by them, the row 'unmatched removed'
    gives the exact boxes' AP back; the matched predictions are untouched."""
    frames = make_frames(30, CLASSES)
    path = write_info(tmp_path / 'info.pkl', frames, CLASSES)
    protocol = AnalysisProtocol()
    exact = prepare_annos([prediction_record(s) for s in gt_as_predictions(frames, CLASSES)],
                          path, protocol)
    base = analyze(exact.gts, exact.dts, exact.cam2imgs, exact.classes, protocol,
                   exact.names)['oracle']['rows']['none']
    samples = gt_as_predictions(frames, CLASSES)
    for s in samples:
        if not len(s['pred_instances_3d']['labels_3d']):
            continue
        for key in ('pred_instances_3d', 'pred_instances'):
            p = s[key]
            for k in list(p.keys()):
                v = p[k]
                t = getattr(v, 'tensor', v)
                dup = torch.cat([t, t[:1]], 0)
                if k in ('bboxes_3d', ):
                    dup[-1, 0] += 30.0  # 30 m to the side: no GT near it
                elif k == 'bboxes':
                    dup[-1] = torch.tensor([0.0, 0.0, 40.0, 40.0])  # a corner: no GT
                elif k.startswith('score'):
                    dup[:-1], dup[-1] = 0.5 * t, 0.9  # the exact ones below 0.45
                p[k] = type(v)(dup, box_dim=v.box_dim, origin=(0.5, 1.0, 0.5)) \
                    if hasattr(v, 'tensor') else dup
    records = [prediction_record(s) for s in samples]
    inp = prepare_annos(records, path, protocol)
    res = analyze(inp.gts, inp.dts, inp.cam2imgs, inp.classes, protocol, inp.names)
    rows = res['oracle']['rows']
    fp_classes = {CLASSES[int(s['pred_instances_3d']['labels_3d'][-1])] for s in samples
                  if len(s['pred_instances_3d']['labels_3d'])}
    assert fp_classes == {'Car'}  # each frame's first object, copied
    for cls in CLASSES:
        assert base[cls]['AP3D'] > 50
        assert rows['matched_only'][cls]['AP3D'] == pytest.approx(base[cls]['AP3D'])
        if cls in fp_classes:
            assert rows['none'][cls]['AP3D'] < base[cls]['AP3D'] - 5
        else:
            assert rows['none'][cls]['AP3D'] == pytest.approx(base[cls]['AP3D'])
    matches = match_frames(inp.gts, inp.dts, inp.classes)
    kept = matched_only_annos(inp.dts, matches)
    assert all(len(k['score']) < len(d['score']) and not np.any(np.isclose(k['score'], 0.9))
               for k, d in zip(kept, inp.dts) if len(d['score']))
    np.testing.assert_array_equal(kept[0]['location'], inp.dts[0]['location'][:-1])
    assert res['oracle']['replaced']['matched_only'] == ['unmatched']


# --------------------------------------------------------------------------- CLI
def _load_tool():
    spec = importlib.util.spec_from_file_location(
        'tool_analyze_errors', osp.join(ROOT, 'tools', 'analyze_errors.py'))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope='module')
def tiny_run(tmp_path_factory):
    """A 2-frame synthetic val split, the shrunk small config and a random model."""
    from monogae.engine.testing import tiny_config_and_checkpoint
    tmp = tmp_path_factory.mktemp('ea_cli')
    config, ckpt = tiny_config_and_checkpoint(str(tmp), frames=1, val_frames=2)
    return tmp, config, ckpt


def test_cli_end_to_end(tiny_run, capsys):
    tmp, config, ckpt = tiny_run
    tool = _load_tool()
    out = str(tmp / 'errors.json')
    tool.main([config, ckpt, '--json', out, '--max-frames', '2', '--cfg-options',
               'model.test_cfg.score_thr=0.0'])
    res = json.loads(open(out).read())
    assert {'classes', 'frames', 'match_iou', 'stats_level', 'distance_bins', 'bin_labels',
            'depth_candidates', 'errors', 'oracle', 'config', 'checkpoint',
            'ann_file'} <= set(res)
    assert res['frames'] == 2 and res['classes'] == CLASSES
    assert res['distance_bins'] == [[0, 30], [30, 60], [60, 90], [90, None]]
    for cls in CLASSES:
        assert set(res['errors'][cls]) == set(res['bin_labels'])
        assert res['errors'][cls]['all']['n_gt'] == sum(
            res['errors'][cls][b]['n_gt'] for b in res['bin_labels'][:-1])
    assert set(res['oracle']['rows']) == {'none', 'depth', 'center', 'size', 'heading',
                                          'all', 'ranking', 'matched_only'}
    n_pred = sum(res['errors'][c]['all']['n_unmatched_pred'] +
                 res['errors'][c]['all']['n_matched'] for c in CLASSES)
    assert n_pred > 0  # the random model's predictions arrived
    # the planes of the info files reach the budget; the breakdown is in the JSON
    assert set(res['errors']['Car']['all']['depth_budget']) >= {'n', 'v_part_m',
                                                                'h_part_m', 'plane_m'}
    assert set(res['oracle']['true_positive_breakdown']) == set(CLASSES)
    text = capsys.readouterr().out
    assert 'Oracle (MonoDLE)' in text and 'Detection and depth' in text


def test_cli_names_missing_files(tiny_run):
    tmp, config, ckpt = tiny_run
    tool = _load_tool()
    with pytest.raises(SystemExit, match='nope.pth'):
        tool.main([config, str(tmp / 'nope.pth')])
    with pytest.raises(SystemExit, match='config not found: .*nope.py'):
        tool.main([str(tmp / 'nope.py'), ckpt])
    with pytest.raises(SystemExit, match='ann_file .*missing_info.pkl'):
        tool.main([config, ckpt, '--cfg-options',
                   f'test_evaluator.ann_file={tmp}/missing_info.pkl'])

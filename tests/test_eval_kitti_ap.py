"""KITTI-protocol AP on CPU (monogae.evaluation.kitti_ap / evaluate)."""
import copy

import numpy as np
import pytest

from monogae.evaluation.evaluate import (evaluate_kitti, format_kitti_table,
                                         kitti_json, parse_iou_settings)
from monogae.evaluation.kitti_ap import (KITTI_DIFFICULTIES, DifficultyLevel,
                                         kitti_eval_ap)

CLASSES = ['Car', 'Pedestrian', 'Cyclist']
IOU = dict(Car=0.5, Pedestrian=0.25, Cyclist=0.25)
DIMS = {'Car': (4.0, 1.5, 2.0), 'Pedestrian': (0.8, 1.7, 0.6),
        'Cyclist': (1.8, 1.7, 0.6), 'Van': (5.0, 2.2, 2.0),
        'DontCare': (1.0, 1.0, 1.0)}


def frame(objs):
    """objs: list of (name, x, z, 2D box, occluded, truncated)."""
    n = len(objs)
    annos = dict(
        name=np.array([o[0] for o in objs], dtype='<U16'),
        truncated=np.array([o[5] for o in objs], dtype=float),
        occluded=np.array([o[4] for o in objs], dtype=float),
        alpha=np.zeros(n),
        bbox=np.array([o[3] for o in objs], dtype=float).reshape(-1, 4),
        dimensions=np.array([DIMS[o[0]] for o in objs],
                            dtype=float).reshape(-1, 3),
        location=np.array([[o[1], 1.6, o[2]] for o in objs],
                          dtype=float).reshape(-1, 3),
        rotation_y=np.zeros(n),
        score=np.zeros(n))
    return annos


def easy_frames(n, classes=CLASSES):
    """n frames with one easy object per class, far apart."""
    frames = []
    for i in range(n):
        objs = []
        for k, cls in enumerate(classes):
            x1 = 100 + 300 * k
            objs.append((cls, -8 + 8 * k, 20 + 0.1 * i,
                         (x1, 100, x1 + 80, 100 + 60 + i % 5), 0, 0.0))
        frames.append(frame(objs))
    return frames


def as_detections(gts, score_base=0.5):
    dts = []
    for i, g in enumerate(gts):
        d = copy.deepcopy(g)
        keep = d['name'] != 'DontCare'
        d = {k: v[keep] for k, v in d.items()}
        # distinct scores so that thresholds are well defined
        d['score'] = score_base + 0.4 * (np.arange(len(d['name'])) + 3 * i) \
            / (3 * len(gts) + 3)
        dts.append(d)
    return dts


def ap(metrics, cls, kind, level, thr, r='R40'):
    return metrics[f'{cls}/{kind}_{r}_{level}@{thr:.2f}']


def test_gt_against_itself_is_100_and_no_predictions_0():
    gts = easy_frames(45)
    metrics, raw = evaluate_kitti(gts, as_detections(gts), CLASSES, IOU)
    for cls in CLASSES:
        for kind in ('AP3D', 'APBEV', 'AP2D'):
            for level in ('easy', 'moderate', 'hard'):
                assert ap(metrics, cls, kind, level,
                          IOU[cls]) == pytest.approx(100.0)
    m11, _ = evaluate_kitti(gts, as_detections(gts), CLASSES, IOU,
                            metric='R11')
    assert ap(m11, 'Car', 'AP3D', 'moderate', 0.5, 'R11') == pytest.approx(
        100.0)
    empty = [{k: v[:0] for k, v in d.items()} for d in as_detections(gts)]
    metrics0, _ = evaluate_kitti(gts, empty, CLASSES, IOU)
    assert all(v == 0.0 for v in metrics0.values())
    assert len(metrics0) == 3 * 3 * 3


def test_few_gt_follow_kitti_recall_sampling():
    """With n < 41 valid GT KITTI samples only n recall positions: a perfect
    detector scores (n - 1) / 40 * 100 in R40 (official KITTI behaviour)."""
    gts = easy_frames(10)
    metrics, _ = evaluate_kitti(gts, as_detections(gts), CLASSES, IOU)
    expected = 9 / 40 * 100
    assert ap(metrics, 'Car', 'AP3D', 'easy', 0.5) == pytest.approx(expected)


def test_shift_across_3d_iou_threshold_flips_the_match():
    """A car shifted along its length by d has 3D IoU (4 - d) / (4 + d):
    0.538 for d = 1.2 (match at 0.5), 0.468 for d = 1.45 (no match)."""
    gts = easy_frames(45, ['Car'])
    for shift, expected in ((1.2, 100.0), (1.45, 0.0)):
        dts = as_detections(gts)
        for d in dts:
            d['location'][:, 0] += shift
        metrics, _ = evaluate_kitti(gts, dts, ['Car'], dict(Car=0.5))
        assert ap(metrics, 'Car', 'AP3D', 'moderate', 0.5) == pytest.approx(
            expected)
        assert ap(metrics, 'Car', 'APBEV', 'moderate', 0.5) == pytest.approx(
            expected)
        # the 2D boxes did not move
        assert ap(metrics, 'Car', 'AP2D', 'moderate', 0.5) == pytest.approx(
            100.0)


def test_hand_computed_precision_recall():
    """4 GT cars; detections ranked TP, FP, TP, TP, FP.

    KITTI thresholds are the TP scores 0.9, 0.7, 0.6: (P, R) = (1, 1/4),
    (2/3, 2/4), (3/4, 3/4); interpolated precision (max over higher recall)
    1, 3/4, 3/4 and recall 3/4 at every threshold.  AP40 = (3/4 + 3/4) /
    40 * 100 = 3.75, AP11 = 1 / 11 * 100.
    """
    boxes = [(100 + 150 * k, 100, 200 + 150 * k, 180) for k in range(5)]
    gt = frame([('Car', -6 + 3 * k, 20, boxes[k], 0, 0.0) for k in range(4)])
    det = frame([('Car', -6 + 3 * k, 20, boxes[k], 0, 0.0) for k in range(4)]
                + [('Car', 9, 20, boxes[4], 0, 0.0)])
    det['score'] = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    det['location'][1, 0] += 30  # det 1 is far from GT 1: FP; GT 1 missed
    det['bbox'][1] += 500
    raw = kitti_eval_ap([gt], [det], ['Car'],
                        parse_iou_settings(dict(Car=0.5), ['Car']),
                        eval_types=['3d'])
    # det scores: TP 0.9 (GT0), FP 0.8, TP 0.7 (GT2), TP 0.6 (GT3), FP 0.5
    p = raw['precision']['3d'][0, 0, 0]
    r = raw['recall']['3d'][0, 0, 0]
    np.testing.assert_allclose(p[:3], [1.0, 0.75, 0.75])
    np.testing.assert_allclose(r[:3], [0.75, 0.75, 0.75])
    assert np.all(p[3:] == 0)
    assert raw['AP40']['3d'][0, 0, 0] == pytest.approx(3.75)
    assert raw['AP11']['3d'][0, 0, 0] == pytest.approx(100 / 11)


def test_difficulty_filtering():
    """Per level, which GT count: KITTI limits on 2D height, occlusion and
    truncation; a detection of an ignored GT is neither TP nor FP."""
    objs = [
        ('Car', -9, 20, (0, 100, 80, 160), 0, 0.0),  # h 60: all levels
        ('Car', -3, 20, (200, 100, 280, 130), 0, 0.0),  # h 30: mod, hard
        ('Car', 3, 20, (400, 100, 480, 160), 1, 0.0),  # occ 1: mod, hard
        ('Car', 9, 20, (600, 100, 680, 160), 2, 0.4),  # occ 2, tr .4: hard
        ('Car', 15, 20, (800, 100, 880, 160), 3, 0.0),  # occ 3: none
        ('Car', 21, 20, (1000, 100, 1080, 120), 0, 0.0),  # h 20: none
    ]
    gts = [frame(objs) for _ in range(41)]
    raw = kitti_eval_ap(gts, as_detections(gts), ['Car'],
                        parse_iou_settings(dict(Car=0.5), ['Car']))
    np.testing.assert_array_equal(raw['num_valid_gt'][0], [41, 123, 164])
    # every valid GT is detected, and detections of ignored GT are not FP
    np.testing.assert_allclose(raw['AP40']['3d'][0, :, 0], 100.0)
    # missing the hard-only object lowers hard, not easy/moderate
    dts = as_detections(gts)
    dts = [{k: v[[0, 1, 2, 4, 5]] for k, v in d.items()} for d in dts]
    raw2 = kitti_eval_ap(gts, dts, ['Car'],
                         parse_iou_settings(dict(Car=0.5), ['Car']))
    ap40 = raw2['AP40']['3d'][0, :, 0]
    assert ap40[0] == pytest.approx(100) and ap40[1] == pytest.approx(100)
    assert ap40[2] < 80


def test_dair_integer_states():
    """DAIR-V2X-I states go straight into the KITTI limits: truncation state
    1 is ignored at every level, occlusion 1 counts from moderate on."""
    objs = [('Car', -6, 20, (0, 100, 80, 160), 0, 0),
            ('Car', 0, 20, (200, 100, 280, 160), 0, 1),
            ('Car', 6, 20, (400, 100, 480, 160), 1, 0)]
    gts = [frame(objs) for _ in range(41)]
    raw = kitti_eval_ap(gts, as_detections(gts), ['Car'],
                        parse_iou_settings(dict(Car=0.5), ['Car']))
    np.testing.assert_array_equal(raw['num_valid_gt'][0], [41, 82, 82])


def test_frames_without_gt_and_false_positives():
    gts = easy_frames(41, ['Car'])
    dts = as_detections(gts, score_base=0.1)
    # empty frames without detections change nothing
    empty = {k: v[:0] for k, v in gts[0].items()}
    m, _ = evaluate_kitti(gts + [empty] * 5, dts + [empty] * 5, ['Car'],
                          dict(Car=0.5))
    assert ap(m, 'Car', 'AP3D', 'easy', 0.5) == pytest.approx(100.0)
    # one false positive above every TP in a frame without GT: precision at
    # every threshold is tp / (tp + 1), interpolated 41/42 everywhere
    fp = frame([('Car', 0, 30, (500, 100, 600, 200), 0, 0.0)])
    fp['score'] = np.array([0.99])
    m, _ = evaluate_kitti(gts + [empty], dts + [fp], ['Car'], dict(Car=0.5))
    assert ap(m, 'Car', 'AP3D', 'easy', 0.5) == pytest.approx(100 * 41 / 42)
    # with no GT at all nothing can be detected: AP 0, not an error
    m, _ = evaluate_kitti([empty, empty], [fp, empty], ['Car'], dict(Car=0.5))
    assert ap(m, 'Car', 'AP3D', 'easy', 0.5) == 0.0


def test_dontcare_suppresses_2d_false_positives_only():
    gts = easy_frames(41, ['Car'])
    dts = as_detections(gts, score_base=0.1)
    dc_box = (500, 100, 600, 200)
    g = frame([('DontCare', 0, 30, dc_box, -1, -1)])
    d = frame([('Car', 0, 30, (510, 110, 590, 190), 0, 0.0)])
    d['score'] = np.array([0.99])
    m, _ = evaluate_kitti(gts + [g], dts + [d], ['Car'], dict(Car=0.5))
    assert ap(m, 'Car', 'AP2D', 'easy', 0.5) == pytest.approx(100.0)
    assert ap(m, 'Car', 'AP3D', 'easy', 0.5) == pytest.approx(100 * 41 / 42)


def test_similar_class_is_ignored_not_false_positive():
    gts = easy_frames(41, ['Car'])
    dts = as_detections(gts, score_base=0.1)
    van = frame([('Van', 0, 30, (500, 100, 600, 200), 0, 0.0)])
    det = frame([('Car', 0, 30, (500, 100, 600, 200), 0, 0.0)])
    det['dimensions'][:] = DIMS['Van']
    det['score'] = np.array([0.99])
    m, raw = evaluate_kitti(gts + [van], dts + [det], ['Car'], dict(Car=0.5))
    assert ap(m, 'Car', 'AP3D', 'easy', 0.5) == pytest.approx(100.0)
    assert raw['num_valid_gt'][0, 0] == 41
    m, _ = evaluate_kitti(gts + [van], dts + [det], ['Car'], dict(Car=0.5),
                          similar_classes={})
    assert ap(m, 'Car', 'AP3D', 'easy', 0.5) == pytest.approx(100 * 41 / 42)


def test_several_settings_custom_levels_table_and_json():
    gts = easy_frames(45)
    settings = [IOU, dict(Car=0.7, Pedestrian=0.5, Cyclist=(0.5, 0.5, 0.5))]
    levels = [DifficultyLevel('all', 0, 99, 99)]
    m, raw = evaluate_kitti(gts, as_detections(gts), CLASSES, settings,
                            difficulties=levels)
    assert m['Car/AP3D_R40_all@0.70'] == pytest.approx(100)
    assert m['Cyclist/AP2D_R40_all@0.25'] == pytest.approx(100)
    table = format_kitti_table(raw, 'header line')
    assert 'header line' in table and 'IoU setting 2' in table
    assert 'Car@0.70' in table and 'AP3D|R40' in table
    js = kitti_json(raw)
    assert js['Car']['3d']['all'] == pytest.approx(100)
    assert set(js['Car']) == {'3d', 'bev', '2d'}


def test_bad_input_errors():
    gts = easy_frames(2)
    dts = as_detections(gts)
    bad = copy.deepcopy(dts)
    bad[1]['location'][0, 2] = np.nan
    with pytest.raises(ValueError, match="detection frame 1.*'location'"):
        evaluate_kitti(gts, bad, CLASSES, IOU)
    with pytest.raises(ValueError, match='no threshold for class'):
        evaluate_kitti(gts, dts, CLASSES, dict(Car=0.5))
    with pytest.raises(ValueError, match='GT frames'):
        evaluate_kitti(gts, dts[:1], CLASSES, IOU)
    with pytest.raises(ValueError, match='no frames'):
        kitti_eval_ap([], [], CLASSES, np.full((1, 3, 3), 0.5))
    missing = copy.deepcopy(dts)
    del missing[0]['score']
    with pytest.raises(ValueError, match="'score' missing"):
        evaluate_kitti(gts, missing, CLASSES, IOU)
    assert KITTI_DIFFICULTIES[1].min_height == 25


def test_numba_kernels_are_mmdet3ds_compiled_with_a_cache():
    """monogae.evaluation.numba_kernels: mmdet3d's kernels re-jitted with cache=True
    (numba's on-disk cache, not its NullCache), the same results as mmdet3d's own."""
    from mmdet3d.evaluation.functional.kitti_utils import eval as kitti_eval
    from numba.core.caching import NullCache

    from monogae.evaluation.numba_kernels import kernels
    k = kernels()
    for name in ('get_thresholds', 'image_box_overlap', 'compute_statistics_jit',
                 'fused_compute_statistics'):
        fn = getattr(k, name)
        assert fn is not getattr(kitti_eval, name), name
        assert not isinstance(fn._cache, NullCache), name
    rng = np.random.default_rng(0)
    a = np.sort(rng.uniform(0, 100, (7, 4)).reshape(7, 2, 2), axis=1).reshape(7, 4)
    b = np.sort(rng.uniform(0, 100, (5, 4)).reshape(5, 2, 2), axis=1).reshape(5, 4)
    a, b = a[:, [0, 2, 1, 3]], b[:, [0, 2, 1, 3]]  # x1, y1, x2, y2
    for crit in (-1, 0, 1):
        np.testing.assert_array_equal(k.image_box_overlap(a, b, crit),
                                      kitti_eval.image_box_overlap(a, b, crit))
    scores = rng.uniform(0, 1, 50)
    assert k.get_thresholds(scores, 30) == kitti_eval.get_thresholds(scores, 30)
    # mmdet3d's module itself is left as it was
    assert kitti_eval.fused_compute_statistics.py_func.__globals__[
        'compute_statistics_jit'] is kitti_eval.compute_statistics_jit

"""monogae.evaluation: KITTI-protocol AP on CPU, the Rope3D score, the KITTI
label format, the robustness protocol and the error analysis.

Registered in mmdet3d's ``METRICS``: ``RoadsideKittiMetric``,
``Rope3DMetric``.
"""
from .error_analysis import (AnalysisProtocol, analyze, format_error_tables,
                             format_oracle_table, match_frame, oracle_annos,
                             protocol_from_metric)
from .evaluate import (apply_protocol, evaluate_kitti, evaluate_rope3d,
                       format_kitti_table, format_rope3d_table, kitti_json,
                       parse_iou_settings, rope3d_json)
from .info_io import (load_info_frames, predictions_to_annos, project_boxes_2d)
from .kitti_ap import (KITTI_DIFFICULTIES, KITTI_SIMILAR_CLASSES,
                       OVERALL_DIFFICULTY, DifficultyLevel, kitti_eval_ap)
from .kitti_format import (read_calib_p2, read_denorm, read_kitti_dir,
                           read_kitti_label, write_kitti_label)
from .metrics import RoadsideKittiMetric, Rope3DMetric
from .overlaps import bev_box_overlap, d3_box_overlap, image_box_overlap
from .protocol import ROPE3D_FINE_TO_COARSE, RoiMask
from .robustness import (format_robustness_table,
                         insert_extrinsic_perturbation, parse_perturb_arg,
                         robustness_settings)

__all__ = [
    'RoadsideKittiMetric', 'Rope3DMetric', 'kitti_eval_ap', 'evaluate_kitti',
    'evaluate_rope3d', 'format_kitti_table', 'format_rope3d_table',
    'kitti_json', 'rope3d_json', 'parse_iou_settings', 'apply_protocol',
    'DifficultyLevel', 'KITTI_DIFFICULTIES', 'OVERALL_DIFFICULTY',
    'KITTI_SIMILAR_CLASSES', 'read_kitti_label', 'write_kitti_label',
    'read_kitti_dir', 'read_denorm', 'read_calib_p2', 'load_info_frames',
    'predictions_to_annos', 'project_boxes_2d', 'bev_box_overlap',
    'd3_box_overlap', 'image_box_overlap', 'RoiMask', 'ROPE3D_FINE_TO_COARSE',
    'insert_extrinsic_perturbation', 'parse_perturb_arg',
    'robustness_settings', 'format_robustness_table', 'AnalysisProtocol',
    'analyze', 'format_error_tables', 'format_oracle_table', 'match_frame',
    'oracle_annos', 'protocol_from_metric'
]

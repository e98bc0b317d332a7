# Settings shared by the roadside monocular 3D detection datasets (mmdet3d 1.x):
# dair_v2x_i_mono3d.py and rope3d_mono3d.py inherit this file and add what is their own
# (dataset type, data root, classes, info files, IoU thresholds).  On its own it is not a
# complete dataset config: the datasets have no type / data_root / ann_file / metainfo and
# the evaluator has no ann_file / iou_thresholds here.
# (img_path in the info files is relative to the folder holding them = data_root).
# (the plugin is imported by default_runtime.py / the top-level configs: custom_imports)

input_modality = dict(use_lidar=False, use_camera=True)
backend_args = None

# network input (W, H); override in derived configs
input_size = (928, 512)
ground_map_stride = 16

train_pipeline = [
    dict(type='LoadImageFromFileMono3D', backend_args=backend_args),
    dict(type='LoadAnnotations3D', with_bbox=True, with_label=True, with_attr_label=False,
         with_bbox_3d=True, with_label_3d=True, with_bbox_depth=True),
    dict(type='ResizeMono3D', scale=input_size, keep_ratio=False),
    dict(type='RandomFlipMono3D', flip_ratio=0.5),
    dict(type='GenerateGroundPlaneMap', mode='refined', stride=ground_map_stride),
    dict(type='PackMonoGAEInputs',
         keys=['img', 'gt_bboxes', 'gt_bboxes_labels', 'gt_bboxes_3d', 'gt_labels_3d',
               'centers_2d', 'depths']),
]
test_pipeline = [
    dict(type='LoadImageFromFileMono3D', backend_args=backend_args),
    dict(type='ResizeMono3D', scale=input_size, keep_ratio=False),
    dict(type='PackMonoGAEInputs', keys=['img']),
]

# dataset settings common to the train and the val/test splits (a name starting with
# "__" stays out of the resulting config)
__dataset_common = dict(
    data_prefix=dict(img=''),
    modality=input_modality,
    load_type='fov_image_based',
    default_cam_key='CAM2',
    box_type_3d='Camera',
    backend_args=backend_args)

train_dataloader = dict(
    batch_size=8,
    num_workers=4,
    persistent_workers=True,
    sampler=dict(type='DefaultSampler', shuffle=True),
    dataset=dict(pipeline=train_pipeline, test_mode=False, **__dataset_common))
val_dataloader = dict(
    batch_size=1,
    num_workers=2,
    persistent_workers=True,
    drop_last=False,
    sampler=dict(type='DefaultSampler', shuffle=False),
    dataset=dict(pipeline=test_pipeline, test_mode=True, **__dataset_common))
test_dataloader = val_dataloader

val_evaluator = dict(type='RoadsideKittiMetric', metric='R40')
test_evaluator = val_evaluator

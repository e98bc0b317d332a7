# DAIR-V2X-I (single-infrastructure-side) monocular 3D detection, mmdet3d 1.x.
# Info files: tools/create_data.py dair-v2x-i --root <raw> --out <data_root>
#             --split-file single-infrastructure-split-data.json
# Pipelines, dataloaders and the evaluator: roadside_mono3d.py (shared with Rope3D).
# (img_path in the info files is relative to the folder holding them = data_root).
# (the plugin is imported by default_runtime.py / the top-level configs: custom_imports)
_base_ = ['./roadside_mono3d.py']

dataset_type = 'DairV2XIDataset'
data_root = 'data/dair-v2x-i/'
dataset_classes = ['Car', 'Pedestrian', 'Cyclist']
metainfo = dict(classes=dataset_classes)

__dataset = dict(type=dataset_type, data_root=data_root, metainfo=metainfo)
train_dataloader = dict(dataset=dict(ann_file='dair_v2x_i_infos_train.pkl', **__dataset))
val_dataloader = dict(dataset=dict(ann_file='dair_v2x_i_infos_val.pkl', **__dataset))
test_dataloader = val_dataloader

val_evaluator = dict(
    ann_file=data_root + 'dair_v2x_i_infos_val.pkl',
    iou_thresholds=dict(Car=0.5, Pedestrian=0.25, Cyclist=0.25))
test_evaluator = val_evaluator

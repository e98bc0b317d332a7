# Rope3D monocular 3D detection (homologous split: official training / validation).
# Info files: tools/create_data.py rope3d --root <raw> --out <data_root>
# Pipelines, dataloaders and the evaluator: roadside_mono3d.py (shared with DAIR-V2X-I).
# (img_path in the info files is relative to the folder holding them = data_root).
# (the plugin is imported by default_runtime.py / the top-level configs: custom_imports)
_base_ = ['./roadside_mono3d.py']

dataset_type = 'Rope3DDataset'
data_root = 'data/rope3d/'
dataset_classes = ['Car', 'Big_Vehicle', 'Pedestrian', 'Cyclist']
metainfo = dict(classes=dataset_classes)

__dataset = dict(type=dataset_type, data_root=data_root, metainfo=metainfo)
train_dataloader = dict(dataset=dict(ann_file='rope3d_infos_train.pkl', **__dataset))
val_dataloader = dict(dataset=dict(ann_file='rope3d_infos_val.pkl', **__dataset))
test_dataloader = val_dataloader

val_evaluator = dict(
    ann_file=data_root + 'rope3d_infos_val.pkl',
    # every evaluated class needs a threshold: Big_Vehicle 0.5 as Car (Rope3D benchmark)
    iou_thresholds=dict(Car=0.5, Big_Vehicle=0.5, Pedestrian=0.25, Cyclist=0.25))
test_evaluator = val_evaluator

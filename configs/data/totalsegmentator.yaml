# TotalSegmentator dataset (Zenodo layout sNNNN/ct.nii.gz + sNNNN/segmentations/vertebrae_L3.nii.gz
# ...): the per-class masks are merged into merge_dir (the dataset folder is never written to).
# For one multi-label file per image use label_pattern (e.g. "{case}_seg") instead.
data:
  class_path: data_modules.dataset_datamodules.TotalSegmentatorDataModule
  init_args:
    max_outside_fraction: 0.35   # keep vertebrae the field of view cuts (their unknown part is ignored)
    root: /path/to/Totalsegmentator_dataset
    image_glob: "*/ct.nii.gz"
    merge_dir: .cache/gnnreg-totalseg/merged
    version: v2
    vertebrae: null
    cache_dir: .cache/gnnreg-totalseg
    spacing: 0.5
    crop_size: [192, 192, 128]
    margin: 8
    reference_choice: medoid
    reference_vertices: 6000
    split: {train: 0.7, val: 0.1, test: 0.2}
    seed: 0

# VerSe 2019/2020 (BIDS rawdata/ + derivatives/, or the flat sample layout), lumbar vertebrae,
# subject-level split (subject = the sub-XXX entity).  gnnreg prepare --config configs/data/verse.yaml
data:
  class_path: data_modules.dataset_datamodules.VerSeDataModule
  init_args:
    max_outside_fraction: 0.35   # keep vertebrae the field of view cuts (their unknown part is ignored)
    root: /path/to/verse
    hu_offset: 0.0
    vertebrae: null          # every complete vertebra; e.g. [L1, L2, L3, L4, L5]
    cache_dir: .cache/gnnreg-verse
    spacing: 0.5
    crop_size: [192, 192, 128]
    margin: 8
    reference_choice: medoid
    reference_vertices: 6000
    split: {train: 0.7, val: 0.1, test: 0.2}
    seed: 0

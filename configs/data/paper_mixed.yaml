# The paper's data (Sec. 3): LumSeg, SpiSeg and xVertSeg mixed, 35 subjects with 175 lumbar
# vertebrae, split by subject into 24 training and 11 test subjects (no validation set).
# Set the three roots to where the datasets are unpacked. Case and subject ids are prefixed with
# the source name (xvertseg-image001), so the datasets cannot collide.
#   gnnreg prepare --config configs/data/paper_mixed.yaml
#   gnnreg fit --config configs/paper.yaml --config configs/data/paper_mixed.yaml
data:
  class_path: data_modules.dataset_datamodules.MixedSpineDataModule
  init_args:
    max_outside_fraction: 0.35   # keep vertebrae the field of view cuts (their unknown part is ignored)
    sources:
      - {name: xvertseg, dataset: xvertseg, root: /path/to/xVertSeg.v1, options: {}}
      - {name: spiseg, dataset: spiseg, root: /path/to/SpiSeg, options: {verify: true}}
      - {name: lumseg, dataset: lumseg, root: /path/to/LumSeg, options: {verify: true}}
    vertebrae: [L1, L2, L3, L4, L5]
    cache_dir: .cache/gnnreg-paper
    spacing: 0.5
    crop_size: [192, 192, 128]
    margin: 8
    reference_choice: medoid
    reference_vertices: 6000
    reference_smoothing: 30
    split: {train: 24, test: 11}
    seed: 0
    batch_size: 1
    num_workers: 4

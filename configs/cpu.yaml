# CPU profile: 2 mm, 48x48x32 crops (the paper's 96x96x64 mm field of view), small networks.
seed_everything: 0
data:
  class_path: data_modules.VertebraDataModule
  init_args:
    root: data/phantoms
    cache_dir: .cache/gnnreg
    spacing: 2.0
    crop_size: [48, 48, 32]
    margin: 2
    reference_vertices: 1500
    reference_smoothing: 30
    split: {train: 0.7, val: 0.1, test: 0.2}
    seed: 0

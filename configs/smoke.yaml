# Smoke profile: the cpu profile shrunk to seconds (3 mm, 32 x 32 x 22 crops, tiny networks, 4
# steps). The test suite exercises every config end to end with it; not for results.
base: cpu.yaml
run_dir: runs/smoke
trainer:
  max_steps: 4
  check_val_every_n_epoch: 1
  log_every_n_steps: 1
model:
  init_args:
    network:
      init_args:
        encoder_channels: [4, 8]
        gnn_hidden: 8
        gnn_layers_per_step: 1
        steps: 2
        alphas: [-3.0, 0.0, 3.0]
    # a 4-step U-Net's mask is no surface to fit a mesh onto
    predicted_fit:
      init_args:
        iterations: 0
    loss:
      init_args:
        delay_schedule: {kind: delay, center: 1, scale: 1}
        seg_schedule: {kind: decay, center: 3, scale: 1}
        edge_schedule: {kind: decay, center: 3, scale: 1}
data:
  init_args:
    cache_dir: .cache/gnnreg-smoke
    spacing: 3.0
    crop_size: [32, 32, 22]
    margin: 1
    reference_choice: random   # three training vertebrae leave the medoid search little to choose from
    reference_vertices: 0      # no decimation: 3 mm surfaces are small already
    split: {train: 3, val: 1, test: 2}   # subject counts, normalised: 6 phantoms -> 3/1/2

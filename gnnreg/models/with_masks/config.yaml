# data settings of the shipped model's training run (read by gnnreg's inference)
data:
  init_args:
    spacing: 2.0
    crop_size:
    - 56
    - 56
    - 32
    hu_window:
    - -1000.0
    - 2000.0
    image_order: 1
    margin: 2
    crop_centre: bbox

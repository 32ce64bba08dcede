# The mask-conditioned model: the CT crop beside a given vertebra mask (gnnreg.model.inputs),
# trained on masks corrupted and withheld as real segmenters and scans give them
# (data_modules.mask_corruption), so one checkpoint runs with a label map's mask or without one.
model:
  init_args:
    network:
      init_args:
        input_mode: image+mask
    # with a given mask, the network's mesh is then fitted onto that mask's surface
    # (gnnreg.model.surface_fit; off: iterations 0), by up to trim_mm from the network's mesh:
    # on real vertebrae the phantom-trained network is that far off (chosen on the real CTs)
    surface_fit:
      init_args:
        iterations: 5
        stiffness: [10.0, 3.0, 1.0]
        trim_mm: 15.0
    # the fitted vertices lie on the mask's surface, so Phi trusts them more than the base's
    # (chosen on the validation split's given-mask track)
    phi:
      init_args:
        smoothing: 1.0
data:
  init_args:
    mask_input:
      dropout: 0.3
      image_dropout: 0.1
      coarsen: 0.4
      jitter: 0.5
      erode_dilate: 0.3
      lose_tip: 0.3
      leak: 0.2
      holes: 0.2

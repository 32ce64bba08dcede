# Training crops with a random bone contrast (data_modules.intensity.BoneContrast): cancellous
# and cortical bone moved over the range real lumbar CTs show, with scanner blur and noise.
data:
  init_args:
    bone_contrast: {}

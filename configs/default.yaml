# Defaults of irgspp/train/config.py spelled out for the common knobs (paper / Ref-Gaussian / IRGS).
data:
  path: assets/scenes/tiny
  resolution: 1
  background: 1.0
stage1:
  iterations: 30000
  init_points: 100000
  sh_degree: 3
  pbr_from: 3000
  lambda_normal: 0.05
  normal_from: 7000
  lambda_mask: 0.1
  env_height: 32
  env_width: 64
  densify_from: 500
  densify_until: 15000
  densify_every: 100
  densify_grad: 0.0002
  opacity_reset_every: 3000
stage2:
  iterations: 10000
  num_pixels: 8192
  counts: [16, 8, 8]
  env_height: 64
  env_width: 128
relight:
  counts: [16, 8, 8]
  denoise: true
  visibility: mesh
eval_every: 1000
eval_views: 4
checkpoint_every: 2000

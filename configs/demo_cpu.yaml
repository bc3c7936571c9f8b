# Short schedule, low resolution: the whole chain on 2 CPU cores within minutes (scripts/demo.py).
base: lowgloss.yaml
data:
  resolution: 2
stage1:
  iterations: 500
  init_points: 6000
  # Shell init: with centres anywhere in the visual hull, a ray's first splat lies a mean free
  # path behind the surface (volume init at opacity 0.5: +0.056 at iteration 0). Centres within
  # 0.02 x extent of the hull's surface at opacity 0.5 start within 0.01 of the GT depth; the
  # optimisation still moves the surface ~0.05 inward (docs/pipeline.md, "Stage-1 depth bias"),
  # but the normal MAE after stage 1 drops 16.4 -> 14.1 deg.
  init_shell: 0.02
  init_opacity: 0.5
  sh_degree: 1
  sh_increase_every: 250
  pbr_from: 100
  normal_from: 200
  densify_from: 100
  densify_until: 400
  densify_every: 50
  opacity_reset_every: 0
  max_splats: 12000
  env_height: 16
  env_width: 32
stage2:
  iterations: 100
  num_pixels: 512
  counts: [4, 2, 2]
  env_height: 32
  env_width: 64
  # Default learning rates: 4x larger ones (0.02, env 0.05) only add noise in 100 iterations of
  # 512 pixels x 8 samples (measured on the demo scene from one stage-1 checkpoint: albedo PSNR
  # 14.24 after stage 1 -> 13.69 with them, 14.11 without; relighting 21.39 vs 21.47).
relight:
  counts: [8, 4, 4]
  mesh_voxels: 128
eval_every: 200
eval_views: 2
checkpoint_every: 200
log_every: 10

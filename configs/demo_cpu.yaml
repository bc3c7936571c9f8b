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
  # Rotations: the splats start randomly oriented (unnormalised quats of norm ~2) and Adam moves
  # each quaternion component by at most lr per step, so at the 2DGS rate 1e-3 500 iterations turn
  # a splat by at most ~15 deg: after stage 1 the splat normals were still 47 deg (median) off the
  # GT surface's, as at the start. At 1e-2 they end 17 deg off. Demo (12 test views): normal MAE
  # 14.08 -> 11.62 deg, NVS 28.73 -> 28.88 dB, relight 21.68/0.878 -> 21.50/0.881.
  lr_quats: 0.01
  # Normal consistency stays 0.05: on top of the rate above, 0.1 gives normal MAE 9.66 (NVS 28.57,
  # relight 21.55/0.883) and 0.2 gives 7.87 (NVS 28.24, relight 21.55/0.882) -- each costs NVS PSNR
  # (docs/pipeline.md, "Stage-1 normals in the short schedule").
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

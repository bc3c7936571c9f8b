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
  # Orientation: each splat's normal starts along the visual hull's outward normal (init_orient:
  # hull, the default; median angle to the nearest GT face 3.6 deg vs 60 for random rotations).
  # Stage-1 runs (docs/pipeline.md, "Oriented stage-1 init"): normal MAE 11.60 -> 10.91 deg,
  # held-out PSNR (2 views) 31.61 -> 31.80 at lr_quats 1e-2 / normal 0.05.
  init_orient: hull
  # Rotations: random starts need lr_quats 1e-2 (at the 2DGS rate 1e-3 Adam turns a splat by at
  # most ~15 deg in 500 iterations; with random init, demo normal MAE 14.08 -> 11.62 deg, NVS
  # 28.73 -> 28.88 dB). With the hull start, 1e-3 keeps the rotations closer to it (stage-1 MAE
  # 9.43 deg) but costs 0.8 dB held-out PSNR (31.01 vs 31.80), so 1e-2 stays.
  lr_quats: 0.01
  # Metallic starts at 0.01 (logit -4.6) and Adam moves a logit by <= lr per step: at the default
  # 5e-3 the 400 PBR iterations lift it to ~0.07 at most, so the metal torus was fitted as a dark
  # dielectric. 0.05 here and in stage 2 (whole demo, same seeds): albedo PSNR 14.25 -> 15.17,
  # relight 21.55 / 0.883 -> 21.78 / 0.890, normal MAE 10.24 -> 9.88, NVS 28.72 -> 28.78. Sweep
  # (albedo / relight / NVS): 0.02: 14.71 / 21.67 / 28.59; 0.1: 15.34 / 21.76 / 28.50.
  lr_metallic: 0.05
  # Roughness starts at 0.25 and moves at 0.01 (2x lr_materials). From the midpoint 0.5 the metal
  # torus (GT roughness 0.24) never turns glossy: a blurred reflection under a still-smooth learned
  # env gives no gradient towards a sharper one (0.58 after the demo; at rate 0.02 it climbs to
  # 0.75). From 0.25 it stays at ~0.2, and the diffuse blob (GT 0.72) climbs to 0.53 within the 400
  # PBR iterations (0.40 at 5e-3, 0.68 at 0.02). Whole demo, same seeds (relight / albedo / normal
  # MAE / roughness MSE): 0.5, 5e-3: 26.03 / 15.25 / 9.83 / 0.049. 0.25, 0.01: 26.23 / 15.55 /
  # 9.71 / 0.037. 0.25, 5e-3: 26.30 / 15.65 / 9.56 / 0.077. 0.25, 0.02: 26.05 / 15.39 / 9.53 /
  # 0.034. 0.5, 0.02: 25.48 / 15.31 / 10.13 / 0.091. At 4x this schedule (2000 + 400 iterations,
  # larger envs): 0.5, 5e-3: 26.92 / 15.50 / 8.16 / 0.026; 0.25, 5e-3: 27.38 / 16.55 / 8.54 /
  # 0.018 (torus 0.244, blob 0.60); 0.25, 0.02: 27.10 / 15.96 / 8.13 / 0.038 (the torus drifts
  # back up to 0.42).
  init_roughness: 0.25
  lr_roughness: 0.01
  # The learned env (log radiance) at 5x the default rate: at 1e-2 the 500 iterations leave it a
  # low-contrast blur (4-8x too bright where the courtyard is dark, 2-4x too dark in the sky;
  # figures/envmap.png), which the metal torus's F0 compensates (0.43 vs 0.85). Whole demo with the
  # roughness start above (relight / albedo / normal MAE / env PSNR, SSIM): 1e-2: 26.17 / 15.50 /
  # 9.56 / 13.71, 0.354. 0.025: 27.04 / 16.65 / 9.45 / 15.05, 0.417. 0.05: 27.63 / 16.98 / 9.11 /
  # 15.69, 0.455 (torus F0 0.51). 0.1: 27.60 / 17.11 / 9.24 / 15.80, 0.449. 0.05 in stage 2 as
  # well: 27.40 / 16.91 / 9.50 / 13.86. 0.05 with the 0.5 roughness start: 27.09 / 16.21 / 9.92.
  lr_env: 0.05
  # Normal consistency stays 0.05: 0.1 gives stage-1 MAE 8.73 (hull, 1e-2) / 8.19 (hull, 1e-3) at
  # 30.86 / 31.01 dB held-out PSNR vs 31.80; with random init the whole demo gave normal MAE 9.66
  # (NVS 28.57, relight 21.55/0.883) at 0.1 and 7.87 (NVS 28.24) at 0.2 -- each costs NVS PSNR
  # (docs/pipeline.md, "Stage-1 normals in the short schedule").
  sh_degree: 1
  sh_increase_every: 250
  pbr_from: 100
  # Normal consistency from the start: the hull-oriented splats already agree with it, and
  # without it they drift (median angle to GT 3.6 -> 25.6 deg by iteration 200). Whole demo,
  # same machine, idle cores (NVS / albedo / normal MAE / relight): random init, from 200:
  # 28.82 / 14.29 / 11.73 / 21.49; hull, from 200: 28.59 / 14.18 / 10.90 / 21.50; hull, from 0:
  # 28.72 / 14.25 / 10.24 / 21.55.
  normal_from: 0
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
  # Rays sorted by direction and origin: faster on CPU threads (slower on a GPU; the
  # stage2.trace_order comment in irgspp/train/config.py has both timings).
  trace_order: coherent
  # Default learning rates: 4x larger ones (0.02, env 0.05) only add noise in 100 iterations of
  # 512 pixels x 8 samples (measured on the demo scene from one stage-1 checkpoint: albedo PSNR
  # 14.24 after stage 1 -> 13.69 with them, 14.11 without; relighting 21.39 vs 21.47). Metallic is
  # the exception (see stage1.lr_metallic).
  lr_metallic: 0.05
relight:
  counts: [8, 4, 4]
  mesh_voxels: 128
eval_every: 200
eval_views: 2
checkpoint_every: 200
log_every: 10

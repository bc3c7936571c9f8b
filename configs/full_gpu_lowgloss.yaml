# Full settings on one GPU for low-gloss scenes without metal (TensoIR-like, e.g. make_scene.py's
# lowgloss presets): configs/full_gpu.yaml with metallic switched off in both stages and stage 1's
# edge-aware albedo smoothness at 0.25 (the overrides of the lowgloss GPU runs in docs/pipeline.md),
# and the learned light's mean radiance pinned per channel (below).
base: full_gpu.yaml
stage1:
  use_metallic: false
  lambda_smooth_albedo: 0.25
  # The smoothness drags the albedo darker and the light brighter along the scale the photos leave
  # free (docs/pipeline.md, "The albedo-light scale drifts"). Full schedule on out/scenes/lowgloss256
  # (Mitsuba GT, H200, 2026-12-25): without this term albedo 20.55 dB at scales 3.5 / 5.2 / 5.5,
  # relighting 28.73 dB, normal MAE 4.42°; with it albedo 28.63 dB at 0.86 / 1.12 / 1.15, relighting
  # 35.02 dB, 4.58° (benchmarks/results/logs/h200_2026-12-25_s25_lowgloss256_envscale_*; the
  # run without it was on an H100, h100_2026-12-25_s24_lowgloss256_*; one run each).
  lambda_env_scale: 1.0
  # Normal consistency at 4x the default: on a scaled CPU schedule (benchmarks/results/
  # lowgloss256_normal_weight_cpu.json) 0.2 cut the normal MAE by 1.3° at 6000 iterations for
  # -2 dB of NVS. Full schedule on out/scenes/lowgloss256 (H100, 2026-12-25, sharing the GPU with a
  # glossy run; benchmarks/results/logs/h100_2026-12-25_s26_lowgloss256_lambda_normal02_*): normal
  # MAE 3.66° (0.05: 4.58°), relighting 35.39 dB (35.02), albedo 28.42 dB (28.63), NVS 43.24
  # (44.04), 795 s in all, peak 0.91 GB. One run each.
  lambda_normal: 0.2
stage2:
  use_metallic: false

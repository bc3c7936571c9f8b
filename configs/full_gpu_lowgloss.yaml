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
stage2:
  use_metallic: false

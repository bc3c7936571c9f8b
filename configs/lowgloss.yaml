# Low-gloss scenes (TensoIR-like): 64x128 env, MIS 16/8/8, metallic learned but mostly 0.
base: default.yaml
stage2:
  counts: [16, 8, 8]
  env_height: 64
  env_width: 128
relight:
  counts: [16, 8, 8]

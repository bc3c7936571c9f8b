# Full settings on one GPU for low-gloss scenes without metal (TensoIR-like, e.g. make_scene.py's
# lowgloss presets): configs/full_gpu.yaml with metallic switched off in both stages and stage 1's
# edge-aware albedo smoothness at 0.25 (the overrides of the lowgloss GPU runs in docs/pipeline.md).
base: full_gpu.yaml
stage1:
  use_metallic: false
  lambda_smooth_albedo: 0.25
stage2:
  use_metallic: false

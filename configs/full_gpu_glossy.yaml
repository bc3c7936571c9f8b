# Full settings on one GPU for glossy scenes (paper schedule: 30k + 10k iterations, MIS 8/4/4, 128x256
# env in stage 2: configs/glossy.yaml). Run with --device cuda.
base: glossy.yaml
stage2:
  num_pixels: 16384
  # As configs/full_gpu.yaml (measured there).
  sync_free_binning: true
  trace_width: 4
relight:
  chunk: 65536

# Full settings on one GPU (paper schedule: 30k + 10k iterations, MIS 16/8/8). Run with --device cuda.
base: lowgloss.yaml
stage2:
  num_pixels: 16384
relight:
  counts: [16, 8, 8]
  chunk: 65536

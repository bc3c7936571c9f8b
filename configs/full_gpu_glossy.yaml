# Full settings on one GPU for glossy scenes (paper schedule: 30k + 10k iterations, MIS 8/4/4, 128x256
# env in stage 2: configs/glossy.yaml). Run with --device cuda.
base: glossy.yaml
stage1:
  # The first full-schedule run on out/scenes/glossy256 (100 views at 256², Mitsuba GT; H200,
  # 2026-12-25, benchmarks/results/logs/h200_2026-12-25_s25_glossy256_unfinished_*) at glossy.yaml's
  # stage 1 (prune 0.005, no cap) densified to 543k splats by iteration 15000 (the low-gloss scene of
  # the same size: 64k) and ran stage 1 at ~60 ms per iteration (sharing the GPU with that run); it
  # was stopped at iteration 26690 of 30000 after 26 min (held-out PSNR 34.2 dB). Pruning as configs/full_gpu.yaml (0.02, measured there) and a cap
  # at twice the 800² goal run's 157k: neither is measured on a glossy scene yet.
  prune_opacity: 0.02
  max_splats: 300000
stage2:
  num_pixels: 16384
  # As configs/full_gpu.yaml (measured there).
  sync_free_binning: true
  trace_width: 4
relight:
  chunk: 65536

# Full settings on one GPU for glossy scenes (paper schedule: 30k + 10k iterations, MIS 8/4/4, 128x256
# env in stage 2: configs/glossy.yaml). Run with --device cuda.
base: glossy.yaml
stage1:
  # The first full-schedule run on out/scenes/glossy256 (100 views at 256², Mitsuba GT; H200,
  # 2026-12-25, benchmarks/results/logs/h200_2026-12-25_s25_glossy256_unfinished_*) at glossy.yaml's
  # stage 1 (prune 0.005, no cap) densified to 543k splats by iteration 15000 (the low-gloss scene of
  # the same size: 64k) and ran stage 1 at ~60 ms per iteration (sharing the GPU with that run); it
  # was stopped at iteration 26690 of 30000 after 26 min (held-out PSNR 34.2 dB). With pruning as
  # configs/full_gpu.yaml (0.02) and the cap below, the whole schedule (H100, 2026-12-25, sharing the
  # GPU with a low-gloss run for its first 13 min; benchmarks/results/logs/h100_2026-12-25_s26_glossy256_cap150k_*):
  # 150k splats from iteration ~4400, stage 1 798 s (~33 ms/it shared, ~16 alone), stage 2 278 s,
  # peak 1.16 GB; relighting 30.20 dB against Mitsuba
  # (city 30.08 / forest 30.32), normal MAE 3.84°, NVS 33.31, albedo 19.56 dB. One run.
  prune_opacity: 0.02
  max_splats: 150000
stage2:
  num_pixels: 16384
  # As configs/full_gpu.yaml (measured there).
  sync_free_binning: true
  trace_width: 4
relight:
  chunk: 65536

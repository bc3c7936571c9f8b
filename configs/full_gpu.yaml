# Full settings on one GPU (paper schedule: 30k + 10k iterations, MIS 16/8/8). Run with --device cuda.
base: lowgloss.yaml
stage1:
  # Prune splats below opacity 0.02 (3DGS / IRGS: 0.005; Ref-Gaussian and 2DGS's cull: 0.05). Goal-size
  # run (100 views at 800², docs/pipeline.md "Stage-1 pruning at the goal size"): 0.005 ends stage 1
  # with 209k splats (H200: 339.8 s; normal MAE 3.25°, stage-1 relighting 29.87 dB), 0.02 with 153k
  # (H100: 297.0 s; 3.09°, 29.79 dB), 0.05 with 98.7k (H100: 201 s; 3.98°, 28.64 dB).
  prune_opacity: 0.02
stage2:
  # 8192 pixels x 32 MIS rays = 2^18 traced rays per iteration, IRGS's stage-2 ray budget
  # (trace_num_rays; the paper keeps IRGS's stage-2 settings) and what full_gpu_glossy's 16384 x 16
  # traces. Until 2026-12-24 this was 16384 (no recorded reason); the demo's stage 2 repeated from one
  # stage-1 checkpoint at half that pixel count gave the same metrics (docs/pipeline.md).
  num_pixels: 8192
  # Tile lists sized without a host sync per iteration (irgspp.raster.BinCapacity): on an H100,
  # stage 2 of the trained 800² model (98.7k splats) 31.2 instead of 34.0 ms per iteration
  # (profile_train.py, 10 iterations; benchmarks/results/logs/h100_2026-12-24_s23_profile_s2trained*).
  sync_free_binning: true
  # The splat tree collapsed to four-wide nodes (GaussianTracer(width=4)): the same outputs bit for bit
  # (its CUDA test, H100), a whole stage-2 iteration of the trained 800² model (157k splats) 24.9 instead
  # of 27.3 ms on an H100 (benchmarks/stage2_trace_cost.py; benchmarks/results/logs/h100_2026-12-25_s24_stage2_trace_cost.json).
  # The 577.6 s goal-size run (2026-12-25) traced the binary tree.
  trace_width: 4
relight:
  counts: [16, 8, 8]
  chunk: 65536

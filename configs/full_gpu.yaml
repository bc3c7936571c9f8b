# Full settings on one GPU (paper schedule: 30k + 10k iterations, MIS 16/8/8). Run with --device cuda.
base: lowgloss.yaml
stage2:
  # 8192 pixels x 32 MIS rays = 2^18 traced rays per iteration, IRGS's stage-2 ray budget
  # (trace_num_rays; the paper keeps IRGS's stage-2 settings) and what full_gpu_glossy's 16384 x 16
  # traces. Until 2026-12-24 this was 16384 (no recorded reason); the demo's stage 2 repeated from one
  # stage-1 checkpoint at half that pixel count gave the same metrics (docs/pipeline.md).
  num_pixels: 8192
relight:
  counts: [16, 8, 8]
  chunk: 65536

# Glossy scenes (GlossySynthetic-like): 128x256 env, MIS 8/4/4 (paper's efficient glossy setting),
# PBR loss earlier in stage 1 so reflections shape the normals, higher-resolution stage-1 env.
base: default.yaml
stage1:
  env_height: 64
  env_width: 128
  pbr_from: 1000
  lambda_normal: 0.1
  # Glossy metals need a glossy start: from roughness 0.5 a metal's reflection stays blurred (no
  # gradient towards sharper ones under a smooth learned env); from 0.25 the demo's metal torus
  # (GT 0.24) reached 0.244 at 2000 + 400 CPU iterations while the diffuse blob climbed to 0.60
  # (configs/demo_cpu.yaml has the runs). Not yet measured at this schedule or on glossy scenes.
  init_roughness: 0.25
stage2:
  counts: [8, 4, 4]
  env_height: 128
  env_width: 256
relight:
  counts: [8, 4, 4]

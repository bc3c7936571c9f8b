# Glossy scenes (GlossySynthetic-like): 128x256 env, MIS 8/4/4 (paper's efficient glossy setting),
# PBR loss earlier in stage 1 so reflections shape the normals, higher-resolution stage-1 env.
base: default.yaml
stage1:
  env_height: 64
  env_width: 128
  pbr_from: 1000
  lambda_normal: 0.1
stage2:
  counts: [8, 4, 4]
  env_height: 128
  env_width: 256
relight:
  counts: [8, 4, 4]

"""Training / relighting / evaluation configuration (frozen dataclasses, loaded by irgspp.config).

``TrainConfig`` is what ``train.py`` reads: ``load_config(TrainConfig, "configs/lowgloss.yaml",
["stage2.iterations=2000"])``. Every field has a default so a YAML file only lists what it changes
(``base: default.yaml`` chains files). The resolved config is written next to the outputs and into
every checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

__all__ = [
    "DataConfig",
    "Stage1Config",
    "Stage2Config",
    "RelightConfig",
    "TrainConfig",
    "GAUSSIAN_RAY_OFFSET",
    "MESH_RAY_OFFSET_VOXELS",
]

# Offset (x scene extent, along the normal) of secondary rays traced through the splats (2DGRT).
# The shading point is the alpha-blended depth of a fuzzy splat layer, under part of that layer:
# on the demo scene after stage 1 it sits ~0.055 (2.5% of the extent) behind the true surface, and
# at 0.01 x extent 2DGRT saw 26% of the cosine lobe occluded where the GT mesh sees 5% (0.741 vs
# 0.947 visibility; 0.933 at 0.03, 0.948 at 0.05). IRGS uses t_min = 0.05 scene units (~0.035 x
# extent on TensoIR objects). Larger offsets miss contact shadows closer than the offset.
GAUSSIAN_RAY_OFFSET = 0.03
# Offset (in TSDF voxels, along the normal) of secondary rays traced against the TSDF mesh when
# relight.ray_offset is None. The fused surface lies up to ~1 voxel from the rasterized shading
# points, on either side (tangent discs stick out of a curved surface, the expected depth mixes a
# fuzzy layer, each voxel resamples the depth maps): on the demo checkpoint 47-87% of the blob's
# G-buffer points were inside the mesh by a median 0.5 voxel (90%: 0.8), and with the renderer's
# own default (2e-3 x mesh diagonal, ~0.15 voxel) their rays hit the mesh they sit on: relighting
# PSNR 21.78 dB; 2 voxels: 26.00 (offset sweep 0.005 / 0.01 / 0.015 / 0.03 / 0.1 x extent: 22.95 /
# 25.67 / 25.99 / 26.00 / 26.00; scripts/oracle_relight.py --run, docs/pipeline.md).
MESH_RAY_OFFSET_VOXELS = 2.0


@dataclass(frozen=True)
class DataConfig:
    """Scene folder and how to read it (see irgspp.data.load_scene)."""

    path: str = "assets/scenes/tiny"
    format: str = "auto"
    resolution: int = 1
    # Background the photos are composited on for the losses: 1 = white (TensoIR / IRGS), 0 = black.
    background: float = 1.0
    # Optional folder of <light>.exr/.hdr relighting maps (TensoIR / NeRO layouts).
    envmap_dir: str | None = None

    def __post_init__(self) -> None:
        if self.resolution < 1:
            raise ValueError(f"data.resolution must be >= 1, got {self.resolution}")
        if not 0.0 <= self.background <= 1.0:
            raise ValueError(f"data.background must be in [0, 1], got {self.background}")


@dataclass(frozen=True)
class Stage1Config:
    """Stage 1 (geometry): 2DGS + per-splat materials + deferred split-sum under a learned env."""

    iterations: int = 30000
    # Initialisation: points sampled in the visual hull of the training masks.
    init_points: int = 100000
    init_opacity: float = 0.1
    # > 0: initial centres only within this fraction of the scene extent of the visual hull's
    # surface (a shell), instead of anywhere inside the hull (0, 3DGS-style volume init).
    init_shell: float = 0.0
    # Initial splat orientation: "hull" = normal along the visual hull's outward normal at the
    # centre (random turn about it), "random" = uniformly random rotations (3DGS/2DGS).
    init_orient: Literal["hull", "random"] = "hull"
    sh_degree: int = 3
    # One more SH degree every this many iterations (3DGS schedule), up to sh_degree.
    sh_increase_every: int = 1000
    # Deferred PBR (split-sum) loss starts here; before, only the SH radiance is fitted.
    pbr_from: int = 3000
    lambda_pbr: float = 1.0
    lambda_rgb: float = 1.0
    dssim: float = 0.2
    lambda_normal: float = 0.05
    normal_from: int = 7000
    lambda_dist: float = 0.0
    dist_from: int = 3000
    lambda_mask: float = 0.1
    # White-balance prior on the learned env (losses.white_balance_light_loss, stage 2's L_light)
    # while the PBR term is on; 0 (default): none, as in Ref-Gaussian.
    lambda_light: float = 0.0
    # Edge-aware albedo smoothness (losses.edge_aware_smoothness, stage 2's L_s on the albedo,
    # guided by the sRGB photo) while the PBR term is on; 0 (default): none, as in Ref-Gaussian.
    # Stage 1 is where the albedo takes the light's wrongly coloured shading (docs/pipeline.md,
    # "The lowgloss scene").
    lambda_smooth_albedo: float = 0.0
    # Anchor of the albedo-light scale (losses.env_scale_loss: the learned env's mean radiance per
    # channel held at the initial env's) while the PBR term is on; 0 (default): none. The
    # albedo smoothness above scales with the albedo, so over a long schedule it trades albedo for
    # light along the scale the photos leave free: lowgloss256 at the full schedule ended stage 1
    # with the albedo 5.1-5.7x too dark (docs/pipeline.md, "The albedo-light scale drifts"). On a
    # scaled CPU schedule 1.0 holds the scale (0.86-1.15 vs 1.14-1.48 at 3000 iterations) but
    # relit 0.7 dB worse there (one seed); at the full schedule on lowgloss256 it held the scale and
    # relit at 35.02 instead of 28.73 dB (H200 / H100, one run each), so configs/full_gpu_lowgloss.yaml
    # sets 1. The default stays 0: not measured on scenes without the albedo smoothness.
    lambda_env_scale: float = 0.0
    # Learned environment (mip-mapped split-sum chain built from it each iteration).
    env_height: int = 32
    env_width: int = 64
    # Constant initial env radiance. None (default): chosen from the photos so that the initial
    # albedo averages 0.5 (stage1.initial_env_radiance) -- light and albedo share a scale
    # ambiguity that the optimisation hardly moves along, so the start fixes the albedo's scale.
    env_init: float | None = None
    env_levels: int = 6
    # Initial roughness of every splat (0.5: the sigmoid's midpoint, logit 0).
    init_roughness: float = 0.5
    # Split-sum shading of the PBR term: "native" = the fused C++/CUDA op (one kernel forward, one
    # backward), "reference" = the torch ops of shading/splitsum.py (same values and gradients to
    # float32 rounding; ~900 more dispatched ops per iteration, which dominate a GPU iteration).
    splitsum_backend: Literal["native", "reference"] = "native"
    # Capture the loss head of an iteration (PBR shading, sRGB, L_c, mask / normal / light /
    # smoothness / distortion terms and their backward: ~200 small ops after the rasterizer) as
    # CUDA graphs, one per set of active terms (stage1.loss_head; torch.cuda.make_graphed_callables).
    # CUDA only (ignored on a CPU). On by default since its CUDA test passed and it timed stage 1
    # of the 800² profile at 7.48 vs 10.85 ms per iteration (300k splats, H200; docs/pipeline.md).
    graph_loss: bool = True
    # Tile lists sized from earlier iterations' pair counts (irgspp.raster.binning.BinCapacity): no
    # host sync per iteration, one per densification step; an iteration whose lists overflow their
    # capacity adds no gradient (counted as bin_overflows in the log). false (default): exact
    # lists, one sync per iteration. Its CUDA test passed (H100 and H200, 2026-12-14); opt-in because
    # the profiles showed no gain (800², GT-surface splats: within noise or slower).
    sync_free_binning: bool = False
    # Adam learning rates (3DGS / Ref-Gaussian values; means scaled by the scene extent).
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_quats: float = 1e-3
    lr_scales: float = 5e-3
    lr_opacity: float = 5e-2
    lr_sh: float = 2.5e-3
    lr_materials: float = 5e-3
    # Metallic logits' rate; None = lr_materials. Adam moves a logit by about lr per step at most,
    # and metallic starts at 0.01 (logit -4.6): reaching 0.9 (+2.2) takes >= 6.8 / lr steps.
    lr_metallic: float | None = None
    # Roughness logits' rate; None = lr_materials (the same Adam bound as lr_metallic's).
    lr_roughness: float | None = None
    lr_env: float = 1e-2
    # Densification (3DGS/2DGS): clone small / split large splats whose mean screen-space
    # gradient exceeds densify_grad (NDC units), prune transparent ones.
    densify_from: int = 500
    densify_until: int = 15000
    densify_every: int = 100
    densify_grad: float = 2e-4
    # A splat larger than this fraction of the scene extent is split rather than cloned.
    percent_dense: float = 0.01
    prune_opacity: float = 0.005
    opacity_reset_every: int = 3000
    max_splats: int = 1000000
    use_metallic: bool = True

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"stage1.iterations must be >= 0, got {self.iterations}")
        if not 0 <= self.sh_degree <= 3:
            raise ValueError(f"stage1.sh_degree must be 0..3, got {self.sh_degree}")
        if not 0.0 < self.init_roughness < 1.0:
            raise ValueError(f"stage1.init_roughness must be in (0, 1), got {self.init_roughness}")
        if self.init_shell < 0:
            raise ValueError(f"stage1.init_shell must be >= 0, got {self.init_shell}")
        if not self.lambda_light >= 0:
            raise ValueError(f"stage1.lambda_light must be >= 0, got {self.lambda_light}")
        if not self.lambda_smooth_albedo >= 0:
            raise ValueError(f"stage1.lambda_smooth_albedo must be >= 0, got {self.lambda_smooth_albedo}")
        if not self.lambda_env_scale >= 0:
            raise ValueError(f"stage1.lambda_env_scale must be >= 0, got {self.lambda_env_scale}")
        if self.lr_metallic is not None and not self.lr_metallic >= 0:
            raise ValueError(f"stage1.lr_metallic must be >= 0 or null, got {self.lr_metallic}")
        if self.lr_roughness is not None and not self.lr_roughness >= 0:
            raise ValueError(f"stage1.lr_roughness must be >= 0 or null, got {self.lr_roughness}")
        if self.init_orient not in ("hull", "random"):
            raise ValueError(f"stage1.init_orient must be 'hull' or 'random', got {self.init_orient!r}")
        if self.splitsum_backend not in ("native", "reference"):
            raise ValueError(
                f"stage1.splitsum_backend must be 'native' or 'reference', got {self.splitsum_backend!r}"
            )
        if self.init_points < 1:
            raise ValueError(f"stage1.init_points must be >= 1, got {self.init_points}")
        if self.env_width != 2 * self.env_height:
            raise ValueError(
                f"stage1.env_width must be 2 * env_height, got {self.env_height}x{self.env_width}"
            )
        if self.densify_every < 1 or self.sh_increase_every < 1:
            raise ValueError("stage1.densify_every and stage1.sh_increase_every must be >= 1")
        if self.env_init is not None and not self.env_init > 0:
            raise ValueError(f"stage1.env_init must be > 0 or null (from the photos), got {self.env_init}")


@dataclass(frozen=True)
class Stage2Config:
    """Stage 2 (materials + light, geometry frozen): MIS on a pixel subset, 2DGRT incident light."""

    iterations: int = 10000
    # Foreground pixels per iteration where the rendering equation is evaluated.
    num_pixels: int = 8192
    # MIS sample counts (n_cosine, n_ggx, n_light) per pixel (paper: 16/8/8 low-gloss).
    counts: tuple[int, int, int] = (16, 8, 8)
    # Light (env-map) sampling; off for scenes whose light is near constant.
    light_sampling: bool = True
    use_metallic: bool = True
    # Indirect term from traced SH radiance (2DGRT); off: visibility only.
    indirect: bool = True
    # 2DGRT k-buffer size and stopping transmittance of stage 2's secondary rays (a ray stops once
    # its transmittance falls below trace_t_min and reports alpha 1: visibility changes by less
    # than trace_t_min per ray). k changes only the speed, never the result: rays with more than k
    # hits traverse the tree again (benchmarks/stage2_trace_cost.py measures both on a model).
    # trace_t_min 0.01 rather than the tracer's 1e-4: on a trained quarter-schedule demo model
    # (H200) a whole stage-2 iteration takes 40.6 instead of 56.5 ms and the traced visibility
    # changes by 2.7e-6 on average (benchmarks/results/stage2_trace_cost_cuda.json).
    trace_k: int = 16
    trace_t_min: float = 0.01
    # Stage 2's 2DGRT tree (GaussianTracer build): "sah_split" (default: each splat's ellipse cut
    # into trace_split x trace_split boxed pieces; the same results bit for bit, 5 instead of 35
    # splat boxes entered per ray on trained splats, a whole stage-2 iteration 36.4 instead of
    # 41.4 ms on an H200, benchmarks/results/stage2_trace_cost_cuda.json; on splats placed on a GT
    # surface it is ~10% slower), "sah" or "lbvh". Built once (geometry is frozen), on the CPU
    # threads: ~2 s for 200k splats on 2 cores.
    trace_build: Literal["lbvh", "sah", "sah_split"] = "sah_split"
    trace_split: int = 3
    # Node width of the traced tree: 2 (binary) or 4 (collapsed to four-wide nodes: about half
    # the levels per ray, four boxes per 128-byte load; the same hits and results bit for bit,
    # tests/test_gstrace.py, also on an H100). On an H100, the trained 800² model (157k splats):
    # the trace alone 21.8 vs 29.5 ms, a whole stage-2 iteration 24.9 vs 27.3 ms
    # (stage2_trace_cost.py; benchmarks/results/logs/h100_2026-12-25_s24_stage2_trace_cost.json);
    # on CPU no faster. configs/full_gpu*.yaml set 4; the built-in default stays 2 because a tree
    # needing more than the four-wide kernels' 96 stack entries cannot be collapsed
    # (GaussianTracer(width=4) raises; stage 2 then traces binary with a warning; no trained tree
    # has needed that so far).
    trace_width: int = 2
    # CUDA launch of stage 2's traces (GaussianTracer.trace schedule): "grid" (one thread per ray)
    # or "persistent" (resident threads taking rays from a counter; the same results). On an H200
    # bench_gstrace's incoherent rays trace 6-11 % faster persistent, but stage 2 of the trained 800²
    # model only 2 % (49.3 vs 50.1 ms per iteration, one profile), so the default stays "grid"
    # (benchmarks/stage2_trace_cost.py compares them).
    trace_schedule: Literal["grid", "persistent"] = "grid"
    # Order of stage 2's traced rays: "pixels" (default: each pixel's samples side by side, as
    # drawn, so a warp's rays share an origin and the tree nodes around it) or "coherent" (sorted
    # by direction octant, then the origin's Morton code, untraced directions last, results
    # scattered back; irgspp.tracing.rayorder; the same results bit for bit). On an H100 a whole
    # stage-2 step of the trained 800² model (98.7k splats) takes 27.0 ms in the pixels' order and
    # 33.5 ms coherent (persistent launch: 26.6 / 32.8; benchmarks/results/logs/
    # h100_2026-12-24_s23_stage2_trace_cost.json), although the warps' rounds fall from 2.2x to
    # 1.5x the rays' own: with 32 rays per pixel a warp is one pixel's rays, whose walks share
    # most nodes (trained demo model: 268 distinct nodes per warp vs 753 sorted; benchmarks/results/
    # stage2_trace_cost_cpu_warp_nodes_32spp.json). On 2 CPU cores coherent is faster (46.9 /
    # 46.2 vs 51.1 / 50.2 ms per step of the trained demo model: the threads take rays one by one,
    # so it is cache locality), so configs/demo_cpu.yaml sets it.
    trace_order: Literal["pixels", "coherent"] = "pixels"
    # Do not trace MIS directions below the shading horizon (zero BRDF: same estimate and
    # gradients, stage2.gaussian_light); false traces every direction (for A/B timing only).
    skip_below_horizon: bool = True
    # MIS sampling block (directions, pdfs, balance weights, f·cos direction factors) and the
    # env lookup of the incident light: "native" = C++/CUDA kernels (mis_directions, env_lookup),
    # "reference" = the torch ops of shading/mis.py and EnvMap.lookup (same RNG stream and
    # formulas, equal to float32 rounding; ~750 more dispatched ops per iteration).
    mis_backend: Literal["native", "reference"] = "native"
    # Tile lists without a host sync per iteration, as stage1.sync_free_binning (opt-in here;
    # configs/full_gpu*.yaml switch it on: 31.2 instead of 34.0 ms per stage-2 iteration on an H100).
    sync_free_binning: bool = False
    # Secondary rays start this far along the normal (x scene extent) to clear the splat layer the
    # shading point lies in (see GAUSSIAN_RAY_OFFSET).
    ray_offset: float = GAUSSIAN_RAY_OFFSET
    env_height: int = 64
    env_width: int = 128
    # Where stage 2's light and albedo start. "stage1" (default): the stage-1 env map (resampled)
    # and per-Gaussian albedo. env_init "mean": a constant, grey env at the stage-1 map's mean
    # radiance; albedo_init "grey": each Gaussian's albedo set to the mean of its stage-1 channels.
    # Both drop the colour that stage 1's split-sum shading traded between light and albedo.
    env_init: Literal["stage1", "mean"] = "stage1"
    albedo_init: Literal["stage1", "grey"] = "stage1"
    # Losses (Eq. 8). Not IRGS's numbers: its TensoIR scripts use lambda_light 0.1 (lego 0.5) on
    # the env radiance of the sampled directions, and smoothness 2 (lego roughness 0.1) on a Sobel
    # gradient averaged over the whole image; here L_light is over env texels and L_s over
    # foreground pixel pairs, so the weights do not transfer one to one (untuned).
    lambda_pbr: float = 1.0
    lambda_rgb: float = 1.0
    lambda_light: float = 0.01
    # What L_light penalises (losses.white_balance_light_loss): "mean" (default) only the map's
    # solid-angle-weighted mean colour, the one cast albedo and light can trade; "texel" (IRGS)
    # each texel's colour, which greys out a light whose colour varies with direction and moves
    # that colour into the albedo the longer stage 2 runs (lowgloss, CPU, relighting 31.05 dB at
    # 400 iterations -> 28.13 at 4000; "mean": 31.43 at 2000; docs/pipeline.md, "Stage 2's light
    # prior").
    light_prior: Literal["texel", "mean"] = "mean"
    lambda_smooth_albedo: float = 0.002
    lambda_smooth_roughness: float = 0.002
    lambda_smooth_metallic: float = 0.002
    # The PBR L1 (pbr_loss l1) is taken on sRGB-encoded values (IRGS), else on linear radiance;
    # the squared losses below weight linear errors by the sRGB slope instead.
    pbr_loss_srgb: bool = True
    # L_pbr's form. "l2_unbiased" (default): the samples split into two independent halves A, B
    # (shading.mis.mis_halves), loss = mean of w (A - y)(B - y), w = the sRGB encoding's squared
    # slope at the target (srgb_slope_sq): an unbiased squared sRGB-like error of the mean render
    # at the same sample count. Needs 0 or >= 2 samples per technique in counts. "l1" (the paper's
    # Eq. 8): L1 on one MIS estimate per pixel; its expectation grows with the estimate's variance,
    # so at few samples it rewards a light and materials that render with less noise (a flatter
    # light, the shading painted into the albedo). "l2": the weighted squared error on the one full
    # estimate (the variance penalty kept: the control that isolates the split). Measured in
    # docs/pipeline.md, "Stage 2's PBR loss".
    pbr_loss: Literal["l1", "l2", "l2_unbiased"] = "l2_unbiased"
    train_sh: bool = True
    lr_albedo: float = 5e-3
    lr_roughness: float = 5e-3
    lr_metallic: float = 5e-3
    lr_sh: float = 1e-3
    lr_env: float = 1e-2
    # Every stage-2 rate decays exponentially to this fraction of itself at the last iteration
    # (1 = constant rates).
    lr_final_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"stage2.iterations must be >= 0, got {self.iterations}")
        if self.light_prior not in ("texel", "mean"):
            raise ValueError(f"stage2.light_prior must be 'texel' or 'mean', got {self.light_prior!r}")
        if not 0 < self.lr_final_factor <= 1:
            raise ValueError(f"stage2.lr_final_factor must be in (0, 1], got {self.lr_final_factor}")
        if self.num_pixels < 1:
            raise ValueError(f"stage2.num_pixels must be >= 1, got {self.num_pixels}")
        if any(c < 0 for c in self.counts) or sum(self.counts) == 0:
            raise ValueError(f"stage2.counts must be >= 0 with a positive sum, got {self.counts}")
        if self.env_width != 2 * self.env_height:
            raise ValueError(
                f"stage2.env_width must be 2 * env_height, got {self.env_height}x{self.env_width}"
            )
        if not 1 <= self.trace_k <= 64:
            raise ValueError(f"stage2.trace_k must be in [1, 64], got {self.trace_k}")
        if self.trace_order not in ("pixels", "coherent"):
            raise ValueError(f"stage2.trace_order must be 'pixels' or 'coherent', got {self.trace_order!r}")
        if self.trace_schedule not in ("grid", "persistent"):
            raise ValueError(
                f"stage2.trace_schedule must be 'grid' or 'persistent', got {self.trace_schedule!r}"
            )
        if not 1 <= self.trace_split <= 8:
            raise ValueError(f"stage2.trace_split must be in [1, 8], got {self.trace_split}")
        if self.trace_width not in (2, 4):
            raise ValueError(f"stage2.trace_width must be 2 or 4, got {self.trace_width}")
        if not 0.0 <= self.trace_t_min < 1.0:
            raise ValueError(f"stage2.trace_t_min must be in [0, 1), got {self.trace_t_min}")
        if self.mis_backend not in ("native", "reference"):
            raise ValueError(f"stage2.mis_backend must be 'native' or 'reference', got {self.mis_backend!r}")
        if self.pbr_loss not in ("l1", "l2", "l2_unbiased"):
            raise ValueError(f"stage2.pbr_loss must be 'l1', 'l2' or 'l2_unbiased', got {self.pbr_loss!r}")
        if self.pbr_loss == "l2_unbiased" and any(c == 1 for c in self.counts):
            raise ValueError(
                f"stage2.pbr_loss=l2_unbiased (the default) splits each technique's samples in two: "
                f"stage2.counts need 0 or >= 2 per technique, got {tuple(self.counts)} "
                f"(or set stage2.pbr_loss=l1)"
            )
        if self.env_init not in ("stage1", "mean"):
            raise ValueError(f"stage2.env_init must be 'stage1' or 'mean', got {self.env_init!r}")
        if self.albedo_init not in ("stage1", "grey"):
            raise ValueError(f"stage2.albedo_init must be 'stage1' or 'grey', got {self.albedo_init!r}")


@dataclass(frozen=True)
class RelightConfig:
    """Relighting renderer settings used by relight.py / evaluate.py."""

    counts: tuple[int, int, int] = (16, 8, 8)
    denoise: bool = True
    # Where secondary rays are traced: a TSDF mesh (paper) or the Gaussians themselves (2DGRT).
    visibility: Literal["mesh", "gaussians", "none"] = "mesh"
    # Secondary-ray offset in units of the scene extent; None: MESH_RAY_OFFSET_VOXELS TSDF voxels
    # (at least irgspp.render.RAY_OFFSET_REL x mesh diagonal) for visibility="mesh",
    # GAUSSIAN_RAY_OFFSET for visibility="gaussians".
    ray_offset: float | None = None
    # TSDF voxels across the object's diameter (2 x extent); 2DGS's recipe is ~512 over the depth range.
    mesh_voxels: int = 256
    # Pixels shaded per batch (bounds memory).
    chunk: int = 16384

    def __post_init__(self) -> None:
        if any(c < 0 for c in self.counts) or sum(self.counts) == 0:
            raise ValueError(f"relight.counts must be >= 0 with a positive sum, got {self.counts}")
        if self.mesh_voxels < 8:
            raise ValueError(f"relight.mesh_voxels must be >= 8, got {self.mesh_voxels}")


@dataclass(frozen=True)
class TrainConfig:
    """Top-level config: data, both stages, relighting, logging."""

    data: DataConfig = field(default_factory=DataConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    relight: RelightConfig = field(default_factory=RelightConfig)
    seed: int = 0
    # Held-out PSNR every eval_every iterations on at most eval_views test views (0: never).
    eval_every: int = 1000
    eval_views: int = 4
    checkpoint_every: int = 2000
    log_every: int = 10
    # Rasterizer low-pass (irgspp.raster): "area" weights 2DGS's screen-space low-pass term by the
    # splat's screen area (no silhouette dilation), "max" is 2DGS's own max(G, G_lowpass).
    # Checkpoints written before this key existed were trained with "max" and load as such.
    lowpass: str = "area"

    def __post_init__(self) -> None:
        if self.lowpass not in ("area", "max"):
            raise ValueError(f"lowpass must be 'area' or 'max', got {self.lowpass!r}")

"""Stage 2 (materials + light), geometry frozen (paper Sec. 3.2, 3.5).

Each iteration renders one training view's G-buffer by rasterization (albedo, roughness, metallic,
normal, depth, SH radiance), picks ``num_pixels`` random foreground pixels and evaluates the
rendering equation there with balance-heuristic MIS (``irgspp.shading.mis_estimate``; counts
(n_cos, n_ggx, n_light) from the config). Incident light along each sample direction comes from
2D Gaussian ray tracing of the frozen splats: a secondary ray from the surface point, offset by
``ray_offset``·extent along the normal, returns the blended opacity α and SH radiance c, and

    L_i(ω) = (1 - α)·L_env(ω) + c           (visibility times env, plus traced indirect light)

The traced SH radiance is detached (it is the stage-1 radiance field, refined only through L_c on
the primary rasterization), so the light gradient reaches the env map through (1 - α)·L_env and
the material gradient through f·cos. Loss (Eq. 8):

    L = λ_rgb·L_c(SH raster) + λ_pbr·L1(PBR, GT)[sampled pixels] + λ_light·L_light(env)
        + λ_s,a·L_s(albedo) + λ_s,r·L_s(roughness) + λ_s,m·L_s(metallic)

Switches: ``use_metallic`` false freezes metallic at 0; ``light_sampling`` false drops the light
strategy (n_light -> 0); ``indirect`` false uses visibility only.

Launch overhead: an iteration waits for the device only inside the rasterizer (its tile-list
length), and not at all with ``sync_free_binning`` (opt-in): the lists are then sized by
``raster.BinCapacity`` from earlier iterations' pair counts (the exact binning runs only on the
first iteration; a step whose lists overflowed adds no gradient). The pixel subset is drawn
on the device (``sample_pixels``: a permutation from ``pix_gen`` restricted to the foreground,
fixed size; the same distribution as the former ``randperm`` over the foreground on the host, but
another random stream), the env sampler is built without its finiteness checks (run.py stops on
a non-finite loss instead), and ``step`` returns tensors. The MIS stream (rng.uniform_block) is unchanged.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from ..constants import SPLAT_T_MIN
from ..envmap import EnvMap
from ..gaussians import Gaussians2D
from ..numerics import linear_to_srgb
from ..raster import BinCapacity
from ..shading.mis import mis_halves, mis_samples
from ..tracing.gaussian import GaussianTracer
from ..tracing.rayorder import coherent_order
from .common import METALLIC_OFF_LOGIT, LearnedEnv, TrainData, render_gbuffer
from .config import Stage2Config
from .losses import (
    edge_aware_smoothness_terms,
    masked_l1,
    reconstruction_loss,
    srgb_slope_sq,
    unbiased_l2,
    white_balance_light_loss,
)

__all__ = ["Stage2Trainer", "gaussian_light"]

# RNG seeds of successive iterations are spaced so their (seed, pixel, sample) streams differ.
_SEED_STRIDE = 7919
# gaussian_light skips directions with dirs·n below -this: far beyond the rounding between the
# world dot product and the shading frame's cosine (~1e-7), so every skipped direction has a zero
# BRDF (cos < MIN_COS there).
HORIZON_SKIP_COS = 1e-5
# Loss-term names of the smoothness of albedo, roughness, metallic (gb.materials' channel groups).
_SMOOTH_TERMS = ("s_albedo", "s_roughness", "s_metallic")


def gaussian_light(
    tracer: GaussianTracer,
    env: EnvMap,
    points: Tensor,
    normal: Tensor,
    offset: float,
    k: int,
    indirect: bool,
    env_backend: str = "reference",
    skip_below_horizon: bool = True,
    t_transmittance: float = SPLAT_T_MIN,
    schedule: str = "grid",
    order: str = "pixels",
):
    """LightFn for mis_estimate: incident radiance from env + 2DGRT at surface points.

    points, normal: [P,3] (normal unit, world). Returns a callback dirs [P,S,3] ->
    (radiance [P,S,3] = (1 - α)·env(dirs) + traced SH radiance (detached), visibility ones [P,S]).
    env_backend: EnvMap.lookup's backend for the env term (the directions are constants).
    skip_below_horizon: directions with dirs·normal < -HORIZON_SKIP_COS are not traced (an empty
    t range: radiance = env, no SH term). The BRDF is zero for them (its cosine is < MIN_COS in
    the shading frame, whose z is this normal up to rounding far below HORIZON_SKIP_COS), so the
    estimate and its gradients are unchanged; about half of the light samples and some GGX
    samples are such directions.
    t_transmittance: the tracer's stopping transmittance (stage2.trace_t_min); schedule its CUDA
    launch (stage2.trace_schedule); order "pixels" traces the rays as laid out (pixel by pixel),
    "coherent" in irgspp.tracing.rayorder.coherent_order and scatters the results back (the same
    values; stage2.trace_order).
    """
    if order not in ("pixels", "coherent"):
        raise ValueError(f"order must be 'pixels' or 'coherent', got {order!r}")

    def light(dirs: Tensor) -> tuple[Tensor, Tensor]:
        p, s = dirs.shape[0], dirs.shape[1]
        o = (points + offset * normal).unsqueeze(1).expand(p, s, 3).reshape(-1, 3).contiguous()
        d = dirs.reshape(-1, 3).contiguous()
        with torch.no_grad():
            t_max: float | Tensor = float("inf")
            if skip_below_horizon:
                cos = (dirs.detach() * normal.detach().unsqueeze(1)).sum(-1).reshape(-1)
                # t_max < t_min = 0: the root box test fails, nothing is traversed.
                t_max = torch.where(cos >= -HORIZON_SKIP_COS, float("inf"), -1.0)
            perm = None
            if order == "coherent":
                active = t_max >= 0 if isinstance(t_max, Tensor) else None
                perm = coherent_order(o, d, active)
                o, d = o[perm], d[perm]
                if isinstance(t_max, Tensor):
                    t_max = t_max[perm]
            tr = tracer.trace(
                o, d.detach(), t_max=t_max, k=k, t_transmittance=t_transmittance, schedule=schedule
            )
            if perm is not None:  # results back to the pixels' layout
                tr = {
                    key: torch.empty_like(v).index_copy_(0, perm, v)
                    for key, v in tr.items()
                    if key in ("alpha", "rgb")
                }
        vis = (1.0 - tr["alpha"]).reshape(p, s, 1)
        rad = vis * env.lookup(dirs.detach() if env_backend == "native" else dirs, backend=env_backend)
        if indirect and "rgb" in tr:
            rad = rad + tr["rgb"].reshape(p, s, 3)
        return rad, torch.ones(p, s, dtype=dirs.dtype, device=dirs.device)

    return light


class Stage2Trainer:
    """Stage-2 optimisation state: frozen splat geometry, materials, SH, learned env, Adam."""

    def __init__(
        self,
        cfg: Stage2Config,
        data: TrainData,
        g: Gaussians2D,
        env: LearnedEnv,
        extent: float,
        seed: int = 0,
    ):
        self.cfg, self.data, self.dev = cfg, data, data.device
        self.iteration = 0
        self.seed = seed
        self.gen = torch.Generator().manual_seed(seed + 1)  # camera choice (on the host)
        self.binner = BinCapacity() if cfg.sync_free_binning else None
        # Pixel subsets: drawn on the device, so choosing them does not wait for it.
        self.pix_gen = torch.Generator(device=data.device).manual_seed(seed + 2)
        self.extent = float(extent)
        self.g = g.to(self.dev)
        if not cfg.use_metallic:
            self.g.metallic_logits = torch.full_like(self.g.metallic_logits, METALLIC_OFF_LOGIT)
        if cfg.albedo_init == "grey":
            a = self.g.albedo.detach().mean(-1, keepdim=True).clamp(1e-4, 1 - 1e-4)
            self.g.albedo_logits = torch.logit(a).expand(-1, 3).contiguous()
        env_map = env.envmap()
        if cfg.env_init == "mean":
            self.env = LearnedEnv.constant(
                float(env_map.data.detach().mean()), cfg.env_height, cfg.env_width, self.dev
            )
        else:
            self.env = LearnedEnv.from_envmap(EnvMap(env_map.data.detach()), cfg.env_height, cfg.env_width)
        self._make_optimizer()
        self._make_tracer()

    def _make_tracer(self) -> None:
        # Geometry is frozen in stage 2: the tree is built once, so the SAH builds pay (same hits
        # as the LBVH tree, bit for bit; 2DGRT incoherent rays at 300k splats 70.1 -> 75.8 M/s on
        # an H100, benchmarks/results/logs/h100_2026-12-14_sah_gstrace_relight.log; the split-
        # reference tree of stage2.trace_build's default is faster again on trained splats).
        # A tree too deep for the four-wide kernels' traversal stack (GaussianTracer(width=4) refuses
        # it; no trained model has needed that so far) is traced binary instead, with a warning, so
        # that a long stage 1 is not lost to a set-up error; `trace_width_used` records it.
        g = self.g

        def make(width: int) -> GaussianTracer:
            return GaussianTracer(
                g.means.detach(),
                g.quats.detach(),
                g.scales.detach(),
                g.opacities.detach(),
                sh=g.sh.detach(),
                build=self.cfg.trace_build,
                split=self.cfg.trace_split,
                width=width,
            )

        try:
            self.tracer = make(self.cfg.trace_width)
            self.trace_width_used = self.cfg.trace_width
        except RuntimeError as e:
            if self.cfg.trace_width != 4 or "stack entries" not in str(e):
                raise
            warnings.warn(
                f"stage 2: the splats' tree is too deep for four-wide tracing ({e}); tracing with "
                "binary nodes instead (stage2.trace_width=2: the same hits, somewhat slower)",
                RuntimeWarning,
                stacklevel=2,
            )
            self.tracer = make(2)
            self.trace_width_used = 2

    def _make_optimizer(self) -> None:
        cfg = self.cfg
        groups = [
            ("albedo_logits", cfg.lr_albedo),
            ("roughness_logits", cfg.lr_roughness),
            ("metallic_logits", cfg.lr_metallic if cfg.use_metallic else 0.0),
            ("sh", cfg.lr_sh if cfg.train_sh else 0.0),
        ]
        params = []
        for t in self.g.parameters().values():
            t.requires_grad_(False)
        for name, lr in groups:
            t = getattr(self.g, name)
            if lr > 0:
                t.requires_grad_(True)
                params.append({"params": [t], "lr": lr, "name": name})
        self.env.raw.requires_grad_(True)
        params.append({"params": [self.env.raw], "lr": cfg.lr_env, "name": "env"})
        # Fused: one kernel per parameter group, and the step counts live on the device.
        self.opt = torch.optim.Adam(params, eps=1e-15, fused=True)
        self._base_lr = {group["name"]: group["lr"] for group in self.opt.param_groups}

    def _update_lr(self) -> None:
        """Exponential decay of every rate to ``lr_final_factor`` of it at the last iteration."""
        f = self.cfg.lr_final_factor
        if f == 1.0:
            return
        t = min(self.iteration / max(self.cfg.iterations - 1, 1), 1.0)
        for group in self.opt.param_groups:
            group["lr"] = self._base_lr[group["name"]] * f**t

    @property
    def counts(self) -> tuple[int, int, int]:
        c = self.cfg.counts
        return (c[0], c[1], c[2] if self.cfg.light_sampling else 0)

    def step(self) -> dict[str, Tensor]:
        """One iteration. Returns the loss terms and ``loss`` as detached 0-dim tensors (reading
        them waits for the device: the loop does it only when it logs)."""
        cfg = self.cfg
        i = int(torch.randint(len(self.data.train_cams), (1,), generator=self.gen))
        cam = self.data.train_cams[i]
        gt = self.data.train_rgb[i]
        mask = self.data.train_mask[i]
        gb = render_gbuffer(
            self.g, cam, self.data.background, detach_geometry=True, with_wo=False, binning=self.binner
        )
        env = self.env.envmap()
        guide = self.data.train_srgb(i)  # the sRGB photo: L_c, the smoothness guide, the PBR target
        terms: dict[str, Tensor] = {}
        pix, valid = self.sample_pixels(mask & (gb.alpha > 0.5))
        seed = self.seed + _SEED_STRIDE * self.iteration
        # Geometry is frozen: alpha and normals carry no gradient. Gathers by index_select, whose
        # backward is an index_add (an indexed read's backward is a sorting index_put).
        a = gb.alpha.detach().reshape(-1).index_select(0, pix)[:, None]
        bg = self.data.background
        if cfg.pbr_loss == "l1":
            pbr = self.render_pixels(gb, cam, pix, env, seed) * a + (1 - a) * bg
            if cfg.pbr_loss_srgb:
                pbr, target = linear_to_srgb(pbr), guide.reshape(-1, 3)[pix]
            else:
                target = gt.reshape(-1, 3)[pix]
            terms["pbr"] = cfg.lambda_pbr * masked_l1(pbr, target, valid)
        else:  # weighted squared error on two independent halves, or ("l2") twice on one estimate
            if cfg.pbr_loss == "l2_unbiased":
                samples = self.render_pixels(gb, cam, pix, env, seed, samples=True)
                est_a, est_b = (h * a + (1 - a) * bg for h in mis_halves(samples, self.counts))
            else:
                est_a = est_b = self.render_pixels(gb, cam, pix, env, seed) * a + (1 - a) * bg
            target = gt.reshape(-1, 3).index_select(0, pix)
            terms["pbr"] = cfg.lambda_pbr * unbiased_l2(est_a, est_b, target, srgb_slope_sq(target), valid)
        if cfg.train_sh and cfg.lambda_rgb > 0:
            terms["rgb"] = cfg.lambda_rgb * reconstruction_loss(linear_to_srgb(gb.rgb), guide)
        if cfg.lambda_light > 0:
            terms["light"] = cfg.lambda_light * white_balance_light_loss(env.data, cfg.light_prior)
        lams = (
            cfg.lambda_smooth_albedo,
            cfg.lambda_smooth_roughness,
            cfg.lambda_smooth_metallic if cfg.use_metallic else 0.0,
        )
        if any(lam > 0 for lam in lams):
            # The three maps in one pass; gb.materials is [albedo 3, roughness, metallic].
            smooth = edge_aware_smoothness_terms(gb.materials, (3, 1, 1), guide, mask)
            for k, (name, lam) in enumerate(zip(_SMOOTH_TERMS, lams, strict=True)):
                if lam > 0:
                    terms[name] = lam * smooth[k]
        vals = torch.stack(list(terms.values()))
        loss = vals.sum()
        # Overflowed tile lists (the render misses splats): no gradient from this view.
        obj = loss if gb.out.bin_complete is None else loss * gb.out.bin_complete
        self.opt.zero_grad(set_to_none=True)
        obj.backward()
        self._update_lr()
        self.opt.step()
        self.iteration += 1
        out = dict(zip(terms, vals.detach().unbind(), strict=True))
        out["loss"] = loss.detach()
        return out

    def sample_pixels(self, fg: Tensor) -> tuple[Tensor, Tensor]:
        """``num_pixels`` distinct random pixels of the foreground ``fg`` [H,W] bool, without a host
        sync: (flat indices [P] int64, valid [P] bool), P = min(num_pixels, H·W).

        A random permutation of all pixels restricted to the foreground, its first P entries: a
        uniformly random subset of min(P, |fg|) foreground pixels (what ``randperm(|fg|)[:P]``
        over the foreground drew, which needs |fg| on the host). Where the foreground has fewer
        than P pixels the remaining slots are not valid; they repeat the first (foreground, where
        there is one) pixel and the loss masks them out.
        """
        flat = fg.reshape(-1)
        n = flat.numel()
        key = torch.where(flat, torch.randperm(n, device=flat.device, generator=self.pix_gen), n)
        key, pix = torch.topk(key, min(self.cfg.num_pixels, n), largest=False, sorted=True)
        valid = key < n
        return torch.where(valid, pix, pix[:1]), valid

    def render_pixels(self, gb, cam, pix: Tensor, env: EnvMap, seed: int, samples: bool = False) -> Tensor:
        """Outgoing radiance [P,3] (linear, not composited) at flat pixel indices pix [P]; with
        ``samples`` the estimate's samples instead, [P,S,3] (``mis_samples``' contrib: their sum is
        the estimate)."""
        cfg = self.cfg
        n = gb.normal.detach().reshape(-1, 3).index_select(0, pix)  # frozen geometry
        mat = gb.materials.reshape(-1, gb.materials.shape[-1]).index_select(0, pix)
        xy = torch.stack([pix % cam.width, pix // cam.width], -1).to(torch.float32) + 0.5
        pts = cam.unproject(xy, gb.depth.detach().reshape(-1).index_select(0, pix))
        # Toward the camera, from the points (mis normalises it): the pixel ray's reverse up to
        # rounding, without rays for the whole image.
        wo = cam.center - pts
        sampler = None
        if self.counts[2] > 0:
            # Rebuilt every step (the env is learned); no finiteness checks, which would wait for
            # the device: a non-finite env shows in the loss, which the training loop checks.
            sampler = EnvMap(env.data.detach()).sampler(check_finite=False)
        light = gaussian_light(
            self.tracer,
            env,
            pts,
            n,
            cfg.ray_offset * self.extent,
            cfg.trace_k,
            cfg.indirect,
            env_backend=cfg.mis_backend,
            skip_below_horizon=cfg.skip_below_horizon,
            t_transmittance=cfg.trace_t_min,
            schedule=cfg.trace_schedule,
            order=cfg.trace_order,
        )
        contrib = mis_samples(
            n.detach(),
            wo.detach(),
            mat[:, :3],
            mat[:, 3],
            mat[:, 4],
            light,
            self.counts,
            seed % (2**32),
            light_sampler=sampler,
            pixel=pix,
            backend=cfg.mis_backend,
        )["contrib"]
        return contrib if samples else contrib.sum(dim=-2)

    # ---- state -------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        state = {f"g.{k}": v.detach() for k, v in self.g.parameters().items()}
        state["env.raw"] = self.env.raw.detach()
        return {
            "state": state,
            "optimizer": self.opt.state_dict(),
            "extent": self.extent,
            "rng": self.gen.get_state(),
            "rng_pixels": self.pix_gen.get_state(),
        }

    def load_state_dict(self, ckpt: dict) -> None:
        st = ckpt["state"]
        self.g = Gaussians2D(**{k[2:]: v.to(self.dev) for k, v in st.items() if k.startswith("g.")})
        self.env = LearnedEnv(st["env.raw"].to(self.dev))
        self.extent = float(ckpt["extent"])
        self._make_optimizer()
        self.opt.load_state_dict(ckpt["optimizer"])
        if "rng" in ckpt:
            self.gen.set_state(ckpt["rng"])
        st = ckpt.get("rng_pixels")
        # A state saved on another kind of device does not fit this generator: keep the seed's.
        if st is not None and st.numel() == self.pix_gen.get_state().numel():
            self.pix_gen.set_state(st)
        self.iteration = int(ckpt["iteration"])
        self._make_tracer()

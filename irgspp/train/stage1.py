"""Stage 1 (geometry), Ref-Gaussian style.

2D Gaussian surfels carry SH radiance and PBR materials (albedo, roughness, metallic). Each
iteration renders one training view; the rasterized G-buffer is shaded deferred with the
split-sum approximation under a learnable environment map (GGX-prefiltered mip chain rebuilt from
it every iteration, so the map gets gradients). Losses:

    L = λ_rgb·L_c(SH radiance) + λ_pbr·L_c(split-sum PBR)     (L_c = (1-λ)L1 + λ(1-SSIM), sRGB)
        + λ_normal·(1 - n·n_depth) + λ_dist·distortion + λ_mask·BCE(alpha, mask)

The PBR term starts at ``pbr_from`` (before, the SH radiance warms the geometry up). The SH radiance
is kept because stage 2 traces it as the indirect light. Densification follows 3DGS/2DGS: the
norm of each splat's screen-space gradient (``RasterOutput.means2d.grad``, in NDC units) is
averaged over the views that saw it; above ``densify_grad`` small splats are cloned and large ones
split in two; transparent ones are pruned; opacities are reset periodically.

Initialisation: splat centres in the visual hull with the photos' colours, each splat's normal
along the hull's outward normal (``init_orient``, ``visual_hull_normals``) or random; the learned env starts
constant at ``env_init`` (default: ``initial_env_radiance``, so that the mean initial albedo is
INIT_ALBEDO_MEAN) and each splat's albedo at colour / env, so the first PBR render already
matches the photos' brightness.

Simplifications (honest list): one view per iteration; no screen-size pruning (no max-radius
output from the rasterizer); Ref-Gaussian's extra "reflection-direction" material tricks and
its initial-stage normal propagation are not implemented.

``Stage1Trainer`` owns the optimizer (the model does not); ``state_dict`` / ``load_state_dict``
carry everything needed to resume bit-for-bit apart from RNG streams of torch ops.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from ..envmap import EnvMap
from ..gaussians import Gaussians2D
from ..numerics import linear_to_srgb
from ..raster import BinCapacity, depth_to_normal, normal_consistency
from ..shading.splitsum import PrefilteredEnv, shade_splitsum
from .common import (
    METALLIC_OFF_LOGIT,
    LearnedEnv,
    TrainData,
    random_quats_about,
    render_gbuffer,
    scene_extent,
    visual_hull_normals,
    visual_hull_points,
)
from .config import Stage1Config
from .losses import (
    edge_aware_smoothness,
    env_log_level,
    env_scale_loss,
    mask_loss,
    reconstruction_loss,
    white_balance_light_loss,
)

__all__ = ["Stage1Trainer"]

GEOMETRY = ("means", "quats", "log_scales", "opacity_logits")
# Opacity after a reset (3DGS: min(o, 0.01)).
OPACITY_RESET = 0.01
# Initial splat size: this fraction of the mean nearest-neighbour-like spacing (extent / N^(1/3)).
INIT_SCALE_FACTOR = 0.5
# Albedo/light share a scale ambiguity; the constant initial light is chosen so that the mean
# initial albedo is this value (typical diffuse reflectance of everyday objects, ~0.5 in TensoIR).
INIT_ALBEDO_MEAN = 0.5
# Initial albedos are clamped into the sigmoid's responsive range.
INIT_ALBEDO_MIN = 0.05
INIT_ALBEDO_MAX = 0.95


# init_orient "hull": warn when fewer splats than this fraction get a hull normal.
_MIN_ORIENTED_FRACTION = 0.5

# Floor of the mean foreground radiance used for the initial light (all-black photos).
_MIN_MEAN_RADIANCE = 1e-4


def initial_env_radiance(data: TrainData) -> float:
    """Constant env radiance under which an albedo of INIT_ALBEDO_MEAN reproduces the mean linear
    foreground colour of the training photos (a Lambertian under a constant env L reflects albedo·L).

    The photos' exposure is arbitrary (synthetic scenes are exposure-scaled, real captures too), so
    a fixed initial light puts the albedo off by the exposure factor, and stage 1 barely moves
    along the albedo-light ambiguity afterwards (measured on the demo scene: a 0.5 start stayed at
    0.45 while the photos need ~0.15, leaving the albedo 4x too dark and the dielectric specular
    3x too bright).
    """
    tot = torch.zeros((), dtype=torch.float64, device=data.device)
    cnt = 0
    for rgb, m in zip(data.train_rgb, data.train_mask, strict=True):
        tot = tot + rgb[m].double().sum()
        cnt += int(m.sum()) * 3
    mean = float(tot) / max(cnt, 1)
    return max(mean, _MIN_MEAN_RADIANCE) / INIT_ALBEDO_MEAN


def _param_lrs(cfg: Stage1Config, extent: float) -> dict[str, float]:
    return {
        "means": cfg.lr_means * extent,
        "quats": cfg.lr_quats,
        "log_scales": cfg.lr_scales,
        "opacity_logits": cfg.lr_opacity,
        "sh": cfg.lr_sh,
        "albedo_logits": cfg.lr_materials,
        "roughness_logits": cfg.lr_materials if cfg.lr_roughness is None else cfg.lr_roughness,
        "metallic_logits": (cfg.lr_materials if cfg.lr_metallic is None else cfg.lr_metallic)
        if cfg.use_metallic
        else 0.0,
        "env": cfg.lr_env,
    }


def pbr_image(
    cfg: Stage1Config, background: float, env: EnvMap, alpha, normal, wo, albedo, roughness, metallic
):
    """Split-sum PBR render [H,W,3] of G-buffer maps under ``env``, composited on the background."""
    pre = PrefilteredEnv(env, levels=cfg.env_levels)
    rad = shade_splitsum(normal, wo, albedo, roughness, metallic, pre, backend=cfg.splitsum_backend)
    # Every pixel is shaded and the uncovered ones are zeroed: selecting the covered ones
    # (nonzero) would make the host wait for the rasterizer in the middle of the step.
    rad = torch.where((alpha > 0)[..., None], rad, 0.0)
    return rad * alpha[..., None] + (1.0 - alpha[..., None]) * background


@dataclass(frozen=True)
class LossFlags:
    """Which stage-1 loss terms an iteration has (they switch on at schedule iterations)."""

    pbr: bool
    mask: bool
    normal: bool
    light: bool
    smooth_albedo: bool
    dist: bool
    env_scale: bool = False

    def terms(self) -> list[str]:
        """Names of the terms, in loss_head's order."""
        names = ["rgb", "pbr"] if self.pbr else ["rgb"]
        for name in ("mask", "normal", "light", "env_scale", "smooth_albedo", "dist"):
            if getattr(self, name):
                names.append(name)
        return names


def loss_head_inputs(
    flags: LossFlags,
    gb,
    dn: Tensor | None,
    env_raw: Tensor,
    data: TrainData,
    i: int,
    env_anchor: Tensor | None = None,
) -> tuple:
    """loss_head's tensor arguments for view i (None where a term is off)."""
    pbr = flags.pbr
    return (
        gb.rgb,
        gb.alpha,
        gb.normal if pbr else None,
        gb.wo if pbr else None,
        gb.albedo if pbr or flags.smooth_albedo else None,
        gb.roughness if pbr else None,
        gb.metallic if pbr else None,
        env_raw if pbr or flags.light or flags.env_scale else None,
        data.train_srgb(i),
        data.train_mask_float(i) if flags.normal or flags.smooth_albedo else None,
        data.train_alpha[i] if flags.mask else None,
        gb.out.normal if flags.normal else None,
        dn,
        gb.out.alpha if flags.normal else None,
        gb.out.distortion if flags.dist else None,
        env_anchor if flags.env_scale else None,
    )


def loss_head(
    cfg: Stage1Config,
    background: float,
    flags: LossFlags,
    rgb: Tensor,
    alpha: Tensor,
    normal: Tensor | None,
    wo: Tensor | None,
    albedo: Tensor | None,
    roughness: Tensor | None,
    metallic: Tensor | None,
    env_raw: Tensor | None,
    gt_s: Tensor,
    mask_f: Tensor | None,
    alpha_gt: Tensor | None,
    out_normal: Tensor | None,
    dn: Tensor | None,
    out_alpha: Tensor | None,
    distortion: Tensor | None,
    env_anchor: Tensor | None = None,
) -> Tensor:
    """The weighted loss terms of one stage-1 view ([T] in LossFlags.terms order) from its G-buffer
    maps: the split-sum PBR render under exp(env_raw), L_c of the SH and PBR renders against the
    sRGB photo gt_s, mask, normal consistency (rendered vs depth normal dn), light prior, albedo
    smoothness, distortion. A function of tensors alone (no host reads), so it can be captured as
    a CUDA graph (stage1.graph_loss)."""
    terms = []
    env = EnvMap(torch.exp(env_raw)) if env_raw is not None else None
    if flags.pbr:
        pbr = pbr_image(cfg, background, env, alpha, normal, wo, albedo, roughness, metallic)
        # Both renders of the view against the photo in one pass (one sRGB encode, one SSIM).
        both = linear_to_srgb(torch.stack((rgb, pbr)))
        lc = reconstruction_loss(both, gt_s, cfg.dssim, per_image=True)
        l_rgb, l_pbr = lc.unbind()
        terms += [cfg.lambda_rgb * l_rgb, cfg.lambda_pbr * l_pbr]
    else:
        terms.append(cfg.lambda_rgb * reconstruction_loss(linear_to_srgb(rgb), gt_s, cfg.dssim))
    if flags.mask:
        terms.append(cfg.lambda_mask * mask_loss(alpha, alpha_gt.clamp(0, 1)))
    if flags.normal:
        nc = normal_consistency(out_normal, dn, out_alpha).squeeze(0).squeeze(-1)
        # Mean over the mask (0 for an empty one) without reading the mask on the host.
        terms.append(cfg.lambda_normal * (nc * mask_f).sum() / mask_f.sum().clamp(min=1.0))
    if flags.light:
        terms.append(cfg.lambda_light * white_balance_light_loss(env.data))
    if flags.env_scale:
        terms.append(cfg.lambda_env_scale * env_scale_loss(env_raw, env_anchor))
    if flags.smooth_albedo:
        terms.append(cfg.lambda_smooth_albedo * edge_aware_smoothness(albedo, gt_s, mask_f))
    if flags.dist:
        terms.append(cfg.lambda_dist * distortion.mean())
    return torch.stack(terms)


class _Laps:
    """Split a span of work into named laps: each call records the seconds since the previous one
    (the device's queued work waited for first, so a lap holds its own kernels)."""

    def __init__(self, device: torch.device, into: dict[str, float]):
        self.device, self.into = device, into
        self.t = self._now()

    def _now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def __call__(self, name: str) -> None:
        t = self._now()
        self.into[name] = t - self.t
        self.t = t


class Stage1Trainer:
    """Stage-1 optimisation state: splats, learned env, Adam, densification statistics."""

    def __init__(self, cfg: Stage1Config, data: TrainData, seed: int = 0, checkpoint: dict | None = None):
        """Fresh splats from the visual hull, or (checkpoint given) the state of a saved run."""
        self.cfg = cfg
        self.data = data
        self.dev = data.device
        self.iteration = 0
        gen = torch.Generator().manual_seed(seed)
        self.gen = gen
        self.binner = BinCapacity() if cfg.sync_free_binning else None
        self._graphs: dict = {}  # captured loss heads (stage1.graph_loss), per active terms and shapes
        # Seconds of each part of a fresh start (device work included), for train.py's set-up record.
        self.init_times: dict[str, float] = {}
        if checkpoint is not None:
            self.load_state_dict(checkpoint)
            return
        lap = _Laps(self.dev, self.init_times)
        pts, cols = visual_hull_points(data.train_cams, data.train_mask, cfg.init_points, gen, data.train_rgb)
        self.extent = scene_extent(pts)
        lap("hull_points")
        if cfg.init_shell > 0:
            # The extent stays the hull's (it scales learning rates and densification thresholds).
            pts, cols = visual_hull_points(
                data.train_cams,
                data.train_mask,
                cfg.init_points,
                gen,
                data.train_rgb,
                shell=cfg.init_shell * self.extent,
            )
        scale = INIT_SCALE_FACTOR * self.extent / max(pts.shape[0], 1) ** (1.0 / 3.0)
        lap("shell_points")
        g = Gaussians2D.from_points(
            pts, colors=cols, scale=scale, opacity=cfg.init_opacity, sh_degree=cfg.sh_degree
        )
        g.quats = self._initial_quats(pts, gen)
        lap("orient")
        env0 = cfg.env_init if cfg.env_init is not None else initial_env_radiance(data)
        lap("env_init")
        # Consistent start: albedo x irradiance (= env0 for a constant map) reproduces the photo colour.
        g.albedo_logits = torch.logit((cols / env0).clamp(INIT_ALBEDO_MIN, INIT_ALBEDO_MAX))
        r0 = cfg.init_roughness
        g.roughness_logits = torch.full_like(g.roughness_logits, math.log(r0 / (1 - r0)))
        if not cfg.use_metallic:
            g.metallic_logits = torch.full_like(g.metallic_logits, METALLIC_OFF_LOGIT)
        self.g = g
        self.env = LearnedEnv.constant(env0, cfg.env_height, cfg.env_width, self.dev)
        # The initial env's mean log radiance per channel (stage1.lambda_env_scale's anchor).
        self.env_anchor = torch.full((3,), math.log(env0), device=self.dev)
        self._make_optimizer()
        self._reset_stats()
        lap("rest")

    def _initial_quats(self, pts: Tensor, gen: torch.Generator) -> Tensor:
        """[N,4] initial rotations: random, or (init_orient "hull") normal along the visual hull's
        outward normal at each centre with a random in-plane turn (random where no view
        constrains the point)."""
        rnd = torch.randn(pts.shape[0], 4, generator=gen).to(self.dev)
        if self.cfg.init_orient == "random":
            return rnd
        d = self.data
        normals, ok = visual_hull_normals(d.train_cams, d.train_mask, pts)
        if float(ok.float().mean()) < _MIN_ORIENTED_FRACTION:
            warnings.warn(
                f"stage1.init_orient=hull: only {int(ok.sum())} of {ok.numel()} splats lie where a "
                "training mask has a silhouette (masks without background?); the rest start random",
                stacklevel=2,
            )
        return torch.where(ok[:, None], random_quats_about(normals, gen), rnd)

    # ---- optimizer ---------------------------------------------------------------------------

    def _params(self) -> dict[str, Tensor]:
        p = self.g.parameters()
        p["env"] = self.env.raw
        return p

    def _make_optimizer(self) -> None:
        lrs = _param_lrs(self.cfg, self.extent)
        groups = []
        for name, t in self._params().items():
            t.requires_grad_(lrs[name] > 0)
            if lrs[name] > 0:
                groups.append({"params": [t], "lr": lrs[name], "name": name})
        # Fused: one kernel per parameter group, and the step counts live on the device.
        self.opt = torch.optim.Adam(groups, eps=1e-15, fused=True)

    def _set_param(self, name: str, t: Tensor) -> None:
        if name == "env":
            self.env.raw = t
        else:
            setattr(self.g, name, t)

    def _replace(self, keep: Tensor | None, extra: dict[str, Tensor] | None) -> None:
        """Prune splats to ``keep`` [N] bool and append ``extra`` splats, carrying Adam moments."""
        for group in self.opt.param_groups:
            name = group["name"]
            if name == "env":
                continue
            old = group["params"][0]
            st = self.opt.state.pop(old, None)
            new = old.detach()
            if keep is not None:
                new = new[keep]
            if extra is not None:
                new = torch.cat([new, extra[name].detach()])
            new = new.contiguous().requires_grad_(True)
            if st:
                for k in ("exp_avg", "exp_avg_sq"):
                    v = st[k][keep] if keep is not None else st[k]
                    if extra is not None:
                        v = torch.cat([v, torch.zeros_like(extra[name])])
                    st[k] = v.contiguous()
                self.opt.state[new] = st
            group["params"][0] = new
            self._set_param(name, new)
        # Parameters without an optimizer group (metallic switched off) follow along.
        grouped = {g["name"] for g in self.opt.param_groups}
        for name, t in self.g.parameters().items():
            if name not in grouped:
                new = t.detach()
                if keep is not None:
                    new = new[keep]
                if extra is not None:
                    new = torch.cat([new, extra[name].detach()])
                self._set_param(name, new.contiguous())

    def _reset_stats(self) -> None:
        n = self.g.num
        self.grad_accum = torch.zeros(n, device=self.dev)
        self.grad_count = torch.zeros(n, device=self.dev)

    # ---- one iteration -----------------------------------------------------------------------

    def active_sh_degree(self, it: int | None = None) -> int:
        it = self.iteration if it is None else it
        return min(self.cfg.sh_degree, it // self.cfg.sh_increase_every)

    def render(self, cam, sh_degree: int | None = None, pbr: bool = True, binning=None) -> dict[str, Tensor]:
        """SH radiance and split-sum PBR images ([H,W,3] linear, on the background) of one view.
        binning: the training step's BinCapacity (None, e.g. for evaluation: exact tile lists)."""
        gb = render_gbuffer(self.g, cam, self.data.background, sh_degree=sh_degree, binning=binning)
        res = {"gb": gb, "rgb": gb.rgb}
        if pbr:
            res["pbr"] = pbr_image(
                self.cfg,
                self.data.background,
                self.env.envmap(),
                gb.alpha,
                gb.normal,
                gb.wo,
                gb.albedo,
                gb.roughness,
                gb.metallic,
            )
        return res

    def step(self) -> dict[str, Tensor | int]:
        """One iteration. Returns the loss terms and ``loss`` as detached 0-dim tensors (reading
        them waits for the device: the loop does it only when it logs) and ``splats`` (int)."""
        cfg, it = self.cfg, self.iteration
        i = int(torch.randint(len(self.data.train_cams), (1,), generator=self.gen))
        cam = self.data.train_cams[i]
        flags = LossFlags(
            pbr=it >= cfg.pbr_from,
            mask=cfg.lambda_mask > 0,
            normal=cfg.lambda_normal > 0 and it >= cfg.normal_from,
            light=cfg.lambda_light > 0 and it >= cfg.pbr_from,
            smooth_albedo=cfg.lambda_smooth_albedo > 0 and it >= cfg.pbr_from,
            dist=cfg.lambda_dist > 0 and it >= cfg.dist_from,
            env_scale=cfg.lambda_env_scale > 0 and it >= cfg.pbr_from,
        )
        gb = render_gbuffer(
            self.g, cam, self.data.background, sh_degree=self.active_sh_degree(), binning=self.binner
        )
        dn = depth_to_normal(gb.out.depth, cam) if flags.normal else None
        inputs = loss_head_inputs(flags, gb, dn, self.env.raw, self.data, i, self.env_anchor)
        head = self._graphed_head(flags, inputs) if self._use_graphs() else None
        # A graph's output is its static buffer, rewritten by the next replay: the step keeps a copy.
        vals = (
            head(*inputs).clone()
            if head is not None
            else loss_head(cfg, self.data.background, flags, *inputs)
        )
        loss = vals.sum()
        # Overflowed tile lists (the render misses splats): no gradient from this view.
        obj = loss if gb.out.bin_complete is None else loss * gb.out.bin_complete
        self.opt.zero_grad(set_to_none=True)
        obj.backward()
        self._accumulate(gb.out, cam.width)
        self._update_lr()
        self.opt.step()
        self.iteration += 1
        self._densify()
        out: dict[str, Tensor | int] = dict(zip(flags.terms(), vals.detach().unbind(), strict=True))
        out["loss"] = loss.detach()
        out["splats"] = self.g.num
        return out

    def _use_graphs(self) -> bool:
        return self.cfg.graph_loss and self.dev.type == "cuda"

    def _graphed_head(self, flags: LossFlags, inputs: tuple):
        """The loss head captured as CUDA graphs (forward and backward), one per set of active
        terms and input shapes (torch.cuda.make_graphed_callables: each call copies the inputs into
        the graph's buffers and replays it; a handful of launches instead of ~200 ops)."""
        key = (flags, tuple(None if t is None else (tuple(t.shape), t.requires_grad) for t in inputs))
        head = self._graphs.get(key)
        if head is None:
            cfg, bg, n_in = self.cfg, self.data.background, len(inputs)
            present = [j for j, t in enumerate(inputs) if t is not None]
            sample = tuple(
                inputs[j].detach().clone().requires_grad_(inputs[j].requires_grad) for j in present
            )

            def present_only(*args):  # loss_head of the present inputs, the absent ones None
                full = [None] * n_in
                for j, a in zip(present, args, strict=True):
                    full[j] = a
                return loss_head(cfg, bg, flags, *full)

            # Captured and replayed on the trainer's device (not the current one: cuda:1 training).
            dev = self.dev

            def on_dev():
                return torch.cuda.device(dev) if dev.type == "cuda" else contextlib.nullcontext()

            with on_dev():
                graphed = torch.cuda.make_graphed_callables(present_only, sample, allow_unused_input=True)

            def head(*args):
                with on_dev():
                    return graphed(*(args[j] for j in present))

            self._graphs[key] = head
        return head

    def _accumulate(self, out, width: int) -> None:
        if out.means2d.grad is None:
            return
        vis = out.visible[0]
        gnorm = out.means2d.grad[0].norm(dim=-1) * (width / 2.0)  # pixel -> NDC units (3DGS)
        # Masked adds instead of boolean indexing (which waits for the device to count).
        self.grad_accum += torch.where(vis, gnorm, 0.0)
        self.grad_count += vis.to(self.grad_count.dtype)

    def _update_lr(self) -> None:
        cfg = self.cfg
        t = min(self.iteration / max(cfg.iterations, 1), 1.0)
        lr = math.exp((1 - t) * math.log(cfg.lr_means) + t * math.log(cfg.lr_means_final)) * self.extent
        for group in self.opt.param_groups:
            if group["name"] == "means":
                group["lr"] = lr

    @torch.no_grad()
    def _densify(self) -> None:
        cfg, it = self.cfg, self.iteration
        if cfg.densify_from <= it <= cfg.densify_until and it % cfg.densify_every == 0:
            grads = self.grad_accum / self.grad_count.clamp(min=1)
            big = grads >= cfg.densify_grad
            smax = self.g.scales.max(dim=-1).values
            small = smax <= cfg.percent_dense * self.extent
            # Clone and split both add one splat net (a split parent becomes two children); under
            # the max_splats budget only the largest gradients are densified.
            room = max(cfg.max_splats - self.g.num, 0)
            if int(big.sum()) > room:
                order = torch.argsort(torch.where(big, grads, torch.full_like(grads, -1.0)), descending=True)
                big = torch.zeros_like(big)
                big[order[:room]] = True
            clone = big & small
            split = big & ~small
            extra = self._clone_split(clone, split)
            # Split parents are replaced by their two children; prune transparent splats too.
            keep = ~split & (self.g.opacities > cfg.prune_opacity)
            self._replace(keep, extra)
            self._reset_stats()
        if self.opacity_reset_at(it):
            lo = math.log(OPACITY_RESET / (1 - OPACITY_RESET))
            self.g.opacity_logits.data.clamp_(max=lo)
            for group in self.opt.param_groups:
                if group["name"] == "opacity_logits":
                    st = self.opt.state.get(group["params"][0])
                    if st:
                        st["exp_avg"].zero_()
                        st["exp_avg_sq"].zero_()

    def opacity_reset_at(self, it: int) -> bool:
        """Whether the step that ends at iteration ``it`` resets the opacities (3DGS schedule): a
        view rendered right after one is nearly transparent (held-out PSNR ~12 dB on the demo
        scene), which the training log marks."""
        cfg = self.cfg
        return cfg.opacity_reset_every > 0 and it % cfg.opacity_reset_every == 0 and it < cfg.densify_until

    def _clone_split(self, clone: Tensor, split: Tensor) -> dict[str, Tensor] | None:
        if not bool(clone.any()) and not bool(split.any()):
            return None
        p = {k: v.detach() for k, v in self.g.parameters().items()}
        parts = []
        if bool(clone.any()):
            parts.append({k: v[clone] for k, v in p.items()})
        if bool(split.any()):
            idx = split.nonzero()[:, 0].repeat(2)
            sp = {k: v[idx] for k, v in p.items()}
            # Two children drawn from the parent's tangent-plane Gaussian, 1/1.6 the size (3DGS).
            q = torch.nn.functional.normalize(sp["quats"], dim=-1)
            w, x, y, z = q.unbind(-1)
            tu = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)
            tv = torch.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], -1)
            s = torch.exp(sp["log_scales"])
            r = torch.randn(idx.shape[0], 2, generator=self.gen).to(self.dev)
            sp["means"] = sp["means"] + (r[:, :1] * s[:, :1]) * tu + (r[:, 1:] * s[:, 1:]) * tv
            sp["log_scales"] = sp["log_scales"] - math.log(1.6)
            parts.append(sp)
        return {k: torch.cat([pp[k] for pp in parts]) for k in p}

    # ---- state -------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        state = {f"g.{k}": v.detach() for k, v in self.g.parameters().items()}
        state["env.raw"] = self.env.raw.detach()
        state["env.anchor"] = self.env_anchor
        state["grad_accum"] = self.grad_accum
        state["grad_count"] = self.grad_count
        return {
            "state": state,
            "optimizer": self.opt.state_dict(),
            "extent": self.extent,
            "rng": self.gen.get_state(),
        }

    def load_state_dict(self, ckpt: dict) -> None:
        st = ckpt["state"]
        self.g = Gaussians2D(**{k[2:]: v.to(self.dev) for k, v in st.items() if k.startswith("g.")})
        self.env = LearnedEnv(st["env.raw"].to(self.dev))
        if "env.anchor" in st:
            self.env_anchor = st["env.anchor"].to(self.dev)
        else:  # written before the anchor was kept: the loaded env's own level
            self.env_anchor = env_log_level(self.env.raw.detach())
        self.extent = float(ckpt["extent"])
        self._make_optimizer()
        self.opt.load_state_dict(ckpt["optimizer"])
        self.grad_accum = st["grad_accum"].to(self.dev)
        self.grad_count = st["grad_count"].to(self.dev)
        if "rng" in ckpt:
            self.gen.set_state(ckpt["rng"])
        self.iteration = int(ckpt["iteration"])

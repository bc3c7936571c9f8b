"""2D Gaussian ray tracing (2DGRT): an LBVH over splat discs, k-buffer marching, autograd.

``GaussianTracer`` builds a BVH over per-splat bounds (the disc where α >= SPLAT_MIN_ALPHA, radius
sqrt(2 ln(o/α_min)) in splat units, as an AABB) with the native op (Morton-code LBVH, Karras 2012
radix tree, bottom-up refit; CPU and CUDA run the same header code, csrc/include/irgspp/gsbvh.h
and raysplat.h). ``trace`` returns per-ray front-to-back blended channels; gradients flow to the
splat parameters (and ray origins/directions) through re-traversal in the backward pass.

Hit rules (identical in ``gaussian_reference.trace_gaussians_reference``, the test oracle):
exact ray-plane intersection, α = min(SPLAT_MAX_ALPHA, o·exp(−(u²+v²)/2)), hits with
α < SPLAT_MIN_ALPHA skipped, hits ordered by (t, splat index), blending stops right after the hit
that takes T below ``t_transmittance``; such a ray reports alpha 1 and channels divided by Σw.
Pixel-centre rays of a camera reproduce ``irgspp.raster.rasterize`` up to its design differences
(blending order, 2DGS low-pass filter, early-stop rule, SH view direction): measured agreement in
docs/pipeline.md, tests in tests/test_gstrace_raster.py.

Backward: re-traversal (not stored hit lists). The backward pass repeats the forward k-buffer
march, so it needs no per-hit memory and no capacity guess, and cannot disagree with the forward
about which hits were blended. Measured on CPU (100k splats on a bumpy sphere, 16k secondary rays,
~10 hits/ray, SH degree 3 + 5 features, one thread): forward 617 ms of which 527 ms (85%) is
traversal + hit tests; forward+backward 1488 ms, so the backward (871 ms) spends ~60% re-traversing.
A stored list (R x hits x 8 bytes: ~21 MB for the IRGS layout of 262k rays) would save about a
third of forward+backward on CPU; on the GPU traversal is latency-bound and the backward is
dominated by atomics as well, so the saving is expected to be similar or smaller. Re-traversal was
kept for simplicity and robustness; switching is local to gstrace_ray.h if GPU numbers ask for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .._native import native_op
from ..constants import SPLAT_T_MIN

__all__ = ["GaussianTracer", "GSTRACE_MAX_K", "GSTRACE_MAX_FEATURES"]

# Mirrors of csrc/gstrace/gstrace.h: the k-buffer lives in registers/local memory (k <= 64) and
# so do the per-ray feature accumulators (F <= 16; IRGS++ uses 5: albedo, roughness, metallic).
GSTRACE_MAX_K = 64
GSTRACE_MAX_FEATURES = 16
# Tree builds (GaussianTracer docstring).
GS_BUILDS = ("lbvh", "sah", "sah_split")
# k-buffer layouts of the native kernels (GaussianTracer.trace(kbuffer=...)), csrc/gstrace/gstrace_ray.h.
KBUFFERS = ("local", "registers")
# Bits of the ops' kbuf argument (csrc/gstrace/gstrace.h): drop repeated keys; persistent CUDA threads.
_KBUF_DEDUP = 2
_KBUF_PERSISTENT = 4
_KBUF_POP_CULL = 8
# CUDA launch schedules of trace(schedule=...): one thread per ray, or persistent threads that take
# the next ray from a counter when theirs is done.
SCHEDULES = ("grid", "persistent")


@dataclass
class _Tree:
    nodes: Tensor  # [max(N-1,1),16] float32
    parents: Tensor  # [2N-1] int32
    leaf_prim: Tensor  # [N] int32 (the splat of each leaf; [R] pieces for "sah_split")
    splats: Tensor  # [N,16] float32 prepared splats


def _check(t, name: str, shape: tuple, device=None) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name}: expected a tensor of shape {shape}, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {t.dtype}")
    if t.dim() != len(shape) or any(s is not None and t.shape[i] != s for i, s in enumerate(shape)):
        want = "[" + ",".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(t.shape)}")
    if device is not None and t.device != device:
        raise ValueError(f"{name}: expected a tensor on {device}, got {t.device}")
    return t


class GaussianTracer:
    """Ray tracer over N 2D Gaussian splats.

    means [N,3], quats [N,4] (w,x,y,z; normalised internally), scales [N,2] (> 0; a splat with a
    scale <= 0 is never hit), opacity [N] (activated, in [0,1]), sh [N,K,3] optional (K >=
    (sh_degree+1)², degree inferred from K when None), features [N,F] optional (F <= 16: albedo,
    roughness, metallic, ...). All float32 on one device (CPU or CUDA); tensors may require grad.

    build: "lbvh" (Morton-code tree built on the splats' device, ~1 ms at 300k splats) or "sah"
    (binned surface-area heuristic on the CPU threads, boxes refitted on the device: fewer boxes
    per ray, for splats that stay put over many traces). refit() keeps the topology either way.
    "sah_split": the SAH tree over split references, each splat's α ≥ 1/255 ellipse cut into a
    ``split`` × ``split`` grid of pieces with a box each (default 3; pieces outside the ellipse
    dropped), so that a ray enters fewer boxes of large tilted splats it does not hit; same hits
    and results as the other trees (a splat reached through several pieces is blended once); built
    on the CPU threads, refit() rebuilds it (benchmarks/gstrace_split_bounds.py measures the boxes).

    width: 2 traces the binary tree; 4 traces it collapsed to four-wide nodes (csrc/include/
    irgspp/gsbvh4.h: a node holds up to four children, so a ray walks about half the levels and
    tests four boxes per 128-byte load), collapsed on the host after every build or refit; the
    same boxes, so the same hits and results bit for bit.

    The tracer keeps references to the parameter tensors. After they change (optimizer step,
    in place or not), call ``refit()`` (same N) or ``rebuild()`` (any N); ``trace`` raises when an
    in-place change was not followed by one of them.
    """

    def __init__(
        self,
        means: Tensor,
        quats: Tensor,
        scales: Tensor,
        opacity: Tensor,
        sh: Tensor | None = None,
        features: Tensor | None = None,
        sh_degree: int | None = None,
        build: str = "lbvh",
        split: int = 3,
        width: int = 2,
    ) -> None:
        if isinstance(width, bool) or not isinstance(width, int) or width not in (2, 4):
            raise ValueError(f"width: expected 2 or 4, got {width!r}")
        if build not in GS_BUILDS:
            raise ValueError(f"build must be one of {GS_BUILDS}, got {build!r}")
        if isinstance(split, bool) or not isinstance(split, int) or not 1 <= split <= 8:
            raise ValueError(f"split: expected an int in [1, 8], got {split!r}")
        self.build = build
        self.split = split
        self.width = width
        self._set(means, quats, scales, opacity, sh, features, sh_degree)
        self.rebuild()

    @classmethod
    def from_gaussians(
        cls, g, features: Tensor | None = None, sh_degree: int | None = None, build: str = "lbvh"
    ) -> GaussianTracer:
        """From a container with means, quats, scales, opacities (or opacity) and optionally sh.

        ``irgspp.gaussians.Gaussians2D`` works directly (its activated ``scales`` / ``opacities``).
        """
        opacity = g.opacities if hasattr(g, "opacities") else g.opacity
        sh = getattr(g, "sh", None)
        return cls(g.means, g.quats, g.scales, opacity, sh, features, sh_degree, build=build)

    # ---- parameters and tree ----------------------------------------------------------------

    def _set(self, means, quats, scales, opacity, sh, features, sh_degree) -> None:
        _check(means, "means", (None, 3))
        n, dev = means.shape[0], means.device
        _check(quats, "quats", (n, 4), dev)
        _check(scales, "scales", (n, 2), dev)
        _check(opacity, "opacity", (n,), dev)
        for name, t in (("means", means), ("quats", quats), ("scales", scales), ("opacity", opacity)):
            if t.dtype != torch.float32:
                raise TypeError(f"{name}: expected float32, got {t.dtype}")
        if sh is not None:
            _check(sh, "sh", (n, None, 3), dev)
            k = sh.shape[1]
            if sh_degree is None:
                sh_degree = round(math.sqrt(k)) - 1
                if (sh_degree + 1) ** 2 != k:
                    raise ValueError(f"sh: K={k} is not a square number; pass sh_degree")
            if sh_degree not in (0, 1, 2, 3) or k < (sh_degree + 1) ** 2:
                raise ValueError(
                    f"sh_degree: expected 0..3 with K >= (degree+1)^2, got {sh_degree} with K={k}"
                )
            if sh.dtype != torch.float32:
                raise TypeError(f"sh: expected float32, got {sh.dtype}")
        if features is not None:
            _check(features, "features", (n, None), dev)
            if features.shape[1] > GSTRACE_MAX_FEATURES:
                raise ValueError(
                    f"features: at most {GSTRACE_MAX_FEATURES} channels, got {features.shape[1]}"
                )
            if features.dtype != torch.float32:
                raise TypeError(f"features: expected float32, got {features.dtype}")
        self.means, self.quats, self.scales, self.opacity = means, quats, scales, opacity
        self.sh, self.features = sh, features
        self.sh_degree = sh_degree if sh is not None else 0

    def _geom(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return tuple(t.detach().contiguous() for t in (self.means, self.quats, self.scales, self.opacity))

    def _stamp(self) -> tuple:
        return tuple(t._version for t in (self.means, self.quats, self.scales, self.opacity))

    @property
    def num_splats(self) -> int:
        return self.means.shape[0]

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def splats_in_tree(self) -> int:
        """Number of splats the tree was built for (its prepared splats)."""
        return self._tree.splats.shape[0]

    @property
    def num_leaves(self) -> int:
        """Leaves of the tree: one per splat, or one per piece for "sah_split"."""
        return self._tree.leaf_prim.shape[0]

    def rebuild(self) -> None:
        """Build the tree from scratch (use after the number of splats changed)."""
        if self.build == "sah_split":
            op = native_op("gstrace_build_sah_split", self.device)
            self._set_tree(_Tree(*op(*self._geom(), self.split)))
        else:
            op = native_op("gstrace_build_sah" if self.build == "sah" else "gstrace_build", self.device)
            self._set_tree(_Tree(*op(*self._geom())))
        self._version = self._stamp()

    def _set_tree(self, tree: _Tree) -> None:
        """The binary tree (kept for refit) and the one traced (it, or its four-wide collapse)."""
        self._tree = tree
        if self.width == 4:
            nodes4 = native_op("gstrace_collapse4", self.device)(tree.nodes)
            self._traced = _Tree(nodes4, tree.parents, tree.leaf_prim, tree.splats)
        else:
            self._traced = tree

    def refit(self) -> None:
        """Recompute the bounds of an unchanged topology after splats moved (same N); a
        split-reference tree ("sah_split") is rebuilt instead (its pieces follow the splats)."""
        if self.build == "sah_split":
            if self.means.shape[0] != self.splats_in_tree:
                raise ValueError(
                    f"refit: the tree has {self.splats_in_tree} splats but there are "
                    f"{self.means.shape[0]} now; call update(...) / rebuild() instead"
                )
            self.rebuild()
            return
        if self.means.shape[0] != self._tree.leaf_prim.shape[0]:
            raise ValueError(
                f"refit: the tree has {self._tree.leaf_prim.shape[0]} splats but there are "
                f"{self.means.shape[0]} now; call update(...) / rebuild() instead"
            )
        if self.num_splats == 0:
            self._version = self._stamp()
            return
        op = native_op("gstrace_refit", self.device)
        nodes, splats = op(self._tree.nodes, self._tree.parents, self._tree.leaf_prim, *self._geom())
        self._set_tree(_Tree(nodes, self._tree.parents, self._tree.leaf_prim, splats))
        self._version = self._stamp()

    def update(self, means, quats, scales, opacity, sh=None, features=None, sh_degree=None) -> None:
        """Replace the parameter tensors: refit when N is unchanged, rebuild otherwise."""
        same_n = means.shape[0] == self.num_splats
        self._set(means, quats, scales, opacity, sh, features, sh_degree)
        self.refit() if same_n else self.rebuild()

    # ---- tracing ----------------------------------------------------------------------------

    def trace(
        self,
        origins: Tensor,
        dirs: Tensor,
        t_min: float | Tensor = 0.0,
        t_max: float | Tensor = float("inf"),
        k: int = 16,
        t_transmittance: float = SPLAT_T_MIN,
        kbuffer: str = "local",
        dedup: bool | None = None,
        schedule: str = "grid",
        pop_cull: bool = False,
    ) -> dict[str, Tensor]:
        """Trace R rays o + t·d, t in (t_min, t_max), through the splats.

        origins [R,3], dirs [R,3] float32 on the tracer's device (dirs non-zero, need not be unit:
        t and depth are in units of |dirs|; SH is evaluated at dirs/|dirs|); t_min, t_max floats
        or [R] tensors; k the k-buffer size (1..64); t_transmittance the stopping threshold;
        kbuffer the native kernels' k-buffer layout (KBUFFERS: "local" arrays, or "registers" for
        k <= 16, every slot at a compile-time index: more registers per ray, no local memory;
        identical results; on an H100 "registers" runs at about half the speed of "local", e.g.
        36.6 vs 75.6 M incoherent rays/s at 300k splats, so "local" is the default; k > 16 uses "local");
        dedup whether the k-buffer drops a hit whose key it already holds (None: only for the
        "sah_split" tree, which reaches a splat through several pieces; the other trees offer each
        key once, so True changes nothing there but the time); schedule the CUDA kernels' launch
        (SCHEDULES: "grid", one thread per ray, or "persistent", resident threads that take the
        next ray from a counter when theirs is done, so the lanes of a warp whose rays end early
        do not idle while one ray is still blending; the same results; the CPU ignores it, its
        threads take rays dynamically anyway; applies to the backward pass too); pop_cull whether
        the traversal skips a deferred BVH node the ray enters beyond the full k-buffer's bound
        without loading it (the same hits; on the CPU an interleaved A/B on a trained model's
        stage-2 rays shows no change beyond noise, -0.1 to +4.7 %; off until timed on a GPU).
        Returns a dict (float32): ``rgb`` [R,3] (SH radiance max(SH(d)+0.5, 0) blended; only with
        sh), ``features`` [R,F] (only with features), ``normal`` [R,3] (splat normals turned to
        face the ray origin, blended, not renormalised), ``depth`` [R] (blended t), ``alpha`` [R]
        (1 for early-terminated rays), ``transmittance`` [R] (1 − alpha), ``num_hits`` [R] int32
        (hits blended; not differentiable). Differentiable w.r.t. the splat parameters, sh,
        features, origins and dirs.
        """
        if self._stamp() != self._version:
            raise RuntimeError(
                "GaussianTracer: splat parameters were modified in place since the BVH was built; "
                "call refit() (same number of splats) or rebuild() first"
            )
        dev = self.device
        _check(origins, "origins", (None, 3), dev)
        r = origins.shape[0]
        _check(dirs, "dirs", (r, 3), dev)
        for name, t in (("origins", origins), ("dirs", dirs)):
            if t.dtype != torch.float32:
                raise TypeError(f"{name}: expected float32, got {t.dtype}")
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= GSTRACE_MAX_K:
            raise ValueError(f"k: expected an int in [1, {GSTRACE_MAX_K}], got {k!r}")
        if kbuffer not in KBUFFERS:
            raise ValueError(f"kbuffer: expected one of {KBUFFERS}, got {kbuffer!r}")
        if not (0.0 <= float(t_transmittance) < 1.0):
            raise ValueError(f"t_transmittance: expected a float in [0, 1), got {t_transmittance}")
        if dedup is None:
            dedup = self.build == "sah_split"
        elif not isinstance(dedup, bool):
            raise TypeError(f"dedup: expected None or a bool, got {dedup!r}")
        if not isinstance(pop_cull, bool):
            raise TypeError(f"pop_cull: expected a bool, got {pop_cull!r}")
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule: expected one of {SCHEDULES}, got {schedule!r}")
        if not dedup and self.build == "sah_split" and self.split > 1:
            raise ValueError("dedup=False with the split-reference tree would blend a splat once per piece")
        tmin = _per_ray(t_min, r, dev, "t_min")
        tmax = _per_ray(t_max, r, dev, "t_max")
        sh = self.sh.contiguous() if self.sh is not None else None
        feats = self.features.contiguous() if self.features is not None else None
        outs = _TraceFn.apply(
            self._traced,
            int(k),
            KBUFFERS.index(kbuffer)
            | (_KBUF_DEDUP if dedup else 0)
            | (_KBUF_PERSISTENT if schedule == "persistent" else 0)
            | (_KBUF_POP_CULL if pop_cull else 0),
            float(t_transmittance),
            self.sh_degree,
            sh is not None,
            feats is not None,
            self.means,
            self.quats,
            self.scales,
            self.opacity,
            sh,
            feats,
            origins.contiguous(),
            dirs.contiguous(),
            tmin,
            tmax,
        )
        rgb, feat, normal, depth, alpha, _trans, nhits = outs
        out: dict[str, Tensor] = {}
        if sh is not None:
            out["rgb"] = rgb
        if feats is not None:
            out["features"] = feat
        out.update(normal=normal, depth=depth, alpha=alpha, transmittance=1.0 - alpha, num_hits=nhits)
        return out


def _per_ray(x, r: int, device, name: str) -> Tensor:
    if isinstance(x, Tensor):
        if x.dim() == 0:
            return x.detach().to(device=device, dtype=torch.float32).expand(r).contiguous()
        if tuple(x.shape) != (r,):
            raise ValueError(f"{name}: expected a float or a [R] tensor with R={r}, got {list(x.shape)}")
        if x.device != device:
            raise ValueError(f"{name}: expected a tensor on {device}, got {x.device}")
        return x.detach().to(torch.float32).contiguous()
    return torch.full((r,), float(x), dtype=torch.float32, device=device)


class _TraceFn(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx,
        tree,
        k,
        kbuf,
        t_trans,
        sh_degree,
        has_sh,
        has_feat,
        means,
        quats,
        scales,
        opacity,
        sh,
        feats,
        o,
        d,
        tmin,
        tmax,
    ):
        op = native_op("gstrace_forward", o.device)
        outs = op(tree.nodes, tree.splats, sh, feats, o, d, tmin, tmax, k, t_trans, sh_degree, kbuf)
        rgb, feat, normal, depth, alpha, trans, nhits = outs
        ctx.tree, ctx.k, ctx.kbuf, ctx.t_trans, ctx.sh_degree = tree, k, kbuf, t_trans, sh_degree
        ctx.has_sh, ctx.has_feat = has_sh, has_feat
        ctx.save_for_backward(
            means, quats, scales, opacity, sh, feats, o, d, tmin, tmax, rgb, feat, normal, depth, trans
        )
        ctx.mark_non_differentiable(trans, nhits)
        return rgb, feat, normal, depth, alpha, trans, nhits

    @staticmethod
    def backward(ctx, g_rgb, g_feat, g_normal, g_depth, g_alpha, _g_trans, _g_nhits):
        means, quats, scales, opacity, sh, feats, o, d, tmin, tmax, rgb, feat, normal, depth, trans = (
            ctx.saved_tensors
        )
        nig = ctx.needs_input_grad
        nig = nig[:2] + nig[3:]  # without kbuf's entry: the indices below are the other inputs'
        need_geom = any(nig[6:10])
        need_sh = ctx.has_sh and nig[10]
        need_feat = ctx.has_feat and nig[11]
        need_rays = nig[12] or nig[13]

        def z(g, like):
            return torch.zeros_like(like) if g is None else g.contiguous()

        op = native_op("gstrace_backward", o.device)
        gm, gq, gs, go, gsh, gf, gor, gdir = op(
            ctx.tree.nodes, ctx.tree.splats,
            *(t.detach().contiguous() for t in (means, quats, scales, opacity)),
            sh.detach() if sh is not None else None, feats.detach() if feats is not None else None,
            o, d, tmin, tmax, rgb, feat, normal, depth, trans,
            z(g_rgb, rgb), z(g_feat, feat), z(g_normal, normal), z(g_depth, depth), z(g_alpha, depth),
            ctx.k, ctx.t_trans, ctx.sh_degree, need_geom, need_sh, need_feat, need_rays, ctx.kbuf,
        )  # fmt: skip
        # tree, k, kbuf, t_trans, sh_degree, has_sh, has_feat and t_min/t_max get no gradient.
        return (
            None, None, None, None, None, None, None,
            gm if nig[6] else None, gq if nig[7] else None, gs if nig[8] else None, go if nig[9] else None,
            gsh if need_sh else None, gf if need_feat else None,
            gor if nig[12] else None, gdir if nig[13] else None,
            None, None,
        )  # fmt: skip

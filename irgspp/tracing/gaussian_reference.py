"""Brute-force pure-torch 2D Gaussian ray tracing (2DGRT): the test oracle of the native tracer.

Every ray is intersected with every splat ([R,N] work and memory, so small scenes only), hits are
sorted by (t, splat index) and alpha-blended front to back with the same rules as the native
k-buffer tracer (``irgspp/tracing/gaussian.py``, ``csrc/gstrace/``):

- splat plane through the mean with normal n = R[:,2]; exact ray-plane intersection
  t = ((μ − o)·n)/(d·n), skipped when |d·n| < MIN_COS·|d| or t ∉ (t_min, t_max);
- local coordinates u = ((p − μ)·R[:,0])/s0, v = ((p − μ)·R[:,1])/s1 (splats with a scale <= 0 are
  never hit); α = min(SPLAT_MAX_ALPHA, o·exp(−(u² + v²)/2)); hits with α < SPLAT_MIN_ALPHA skipped;
- a hit is blended when the transmittance before it is >= t_transmittance (i.e. blending stops
  right after the hit that takes T below the threshold); a ray stopped that way is
  "terminated": it reports alpha 1 and its channels divided by the accumulated weight Σw = 1 − T.

Differentiable by autograd in float32 or float64 (the sort and masks are piecewise constant).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..constants import MIN_COS, SPLAT_MAX_ALPHA, SPLAT_MIN_ALPHA, SPLAT_T_MIN
from ..sh import SH_OFFSET, sh_basis
from ..splat import quat_to_rotmat


def _per_ray(x, r: int, like: Tensor, name: str) -> Tensor:
    if isinstance(x, Tensor):
        if x.dim() == 0:
            return x.to(like).expand(r)
        if tuple(x.shape) != (r,):
            raise ValueError(f"{name}: expected a float or a [R] tensor with R={r}, got {tuple(x.shape)}")
        return x.to(like)
    return torch.full((r,), float(x), dtype=like.dtype, device=like.device)


def trace_gaussians_reference(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacity: Tensor,
    origins: Tensor,
    dirs: Tensor,
    t_min: float | Tensor = 0.0,
    t_max: float | Tensor = float("inf"),
    sh: Tensor | None = None,
    features: Tensor | None = None,
    sh_degree: int | None = None,
    t_transmittance: float = SPLAT_T_MIN,
) -> dict[str, Tensor]:
    """Trace R rays through N splats by brute force.

    means [N,3], quats [N,4] (w,x,y,z, normalised here), scales [N,2], opacity [N] (activated, in
    [0,1]), sh [N,K,3] optional, features [N,F] optional; origins [R,3], dirs [R,3] (non-zero, need
    not be unit: t and depth are in units of |dirs|); t_min, t_max floats or [R].
    Returns a dict: ``rgb`` [R,3] (if sh), ``features`` [R,F] (if features), ``normal`` [R,3]
    (splat normals turned towards the ray origin), ``depth`` [R] (blended t), ``alpha`` [R],
    ``transmittance`` [R] (1 − alpha), ``num_hits`` [R] int64 (hits blended), ``terminated`` [R] bool.
    """
    n, r = means.shape[0], origins.shape[0]
    dt = torch.promote_types(means.dtype, origins.dtype)
    tmin = _per_ray(t_min, r, origins.to(dt), "t_min")
    tmax = _per_ray(t_max, r, origins.to(dt), "t_max")
    rot = quat_to_rotmat(quats.to(dt))  # [N,3,3]
    r0, r1, nrm = rot[..., 0], rot[..., 1], rot[..., 2]
    o = origins.to(dt)[:, None, :]  # [R,1,3]
    d = dirs.to(dt)[:, None, :]
    mu = means.to(dt)[None]  # [1,N,3]
    dlen = torch.linalg.vector_norm(dirs.to(dt), dim=-1)  # [R]
    dn = (d * nrm[None]).sum(-1)  # [R,N]
    a = ((mu - o) * nrm[None]).sum(-1)
    ok = dn.abs() >= MIN_COS * dlen[:, None]
    t = a / torch.where(ok, dn, torch.ones_like(dn))
    ok = ok & (t > tmin[:, None]) & (t < tmax[:, None])
    s = scales.to(dt)
    good_s = (s[:, 0] > 0) & (s[:, 1] > 0)
    s_safe = torch.where(good_s[:, None], s, torch.ones_like(s))
    diff = o + t[..., None] * d - mu  # [R,N,3]
    u = (diff * r0[None]).sum(-1) / s_safe[None, :, 0]
    v = (diff * r1[None]).sum(-1) / s_safe[None, :, 1]
    alpha = torch.clamp_max(opacity.to(dt)[None] * torch.exp(-0.5 * (u * u + v * v)), SPLAT_MAX_ALPHA)
    ok = ok & good_s[None] & (alpha >= SPLAT_MIN_ALPHA)
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))

    # Front-to-back order; a stable sort keeps ties in splat-index order, like the native tracer.
    key = torch.where(ok, t, torch.full_like(t, float("inf"))).detach()
    order = torch.sort(key, dim=1, stable=True).indices
    a_s = torch.gather(alpha, 1, order)
    # Transmittance before each hit (exclusive product); [R,0] for an empty scene.
    t_excl = torch.cumprod(torch.cat([torch.ones_like(a_s[:, :1]), 1.0 - a_s], dim=1), dim=1)[:, :n]
    processed = (t_excl.detach() >= t_transmittance) & torch.gather(ok, 1, order)
    w_s = torch.where(processed, a_s * t_excl, torch.zeros_like(a_s))
    trans = torch.where(processed, 1.0 - a_s, torch.ones_like(a_s)).prod(dim=1)  # [R]
    w = torch.zeros_like(w_s).scatter(1, order, w_s)  # back to splat order, [R,N]
    terminated = trans.detach() < t_transmittance
    norm = torch.where(terminated, 1.0 / torch.clamp_min(1.0 - trans, 1e-30), torch.ones_like(trans))

    def blend(c: Tensor) -> Tensor:  # c [R,N,C] -> [R,C]
        return torch.einsum("rn,rnc->rc", w, c) * norm[:, None]

    out: dict[str, Tensor] = {}
    if sh is not None:
        k = sh.shape[1]
        deg = sh_degree if sh_degree is not None else round(k**0.5) - 1
        nb = (deg + 1) ** 2
        basis = sh_basis(dirs.to(dt) / dlen[:, None], deg)  # [R,nb]
        raw = torch.einsum("rk,nkc->rnc", basis, sh.to(dt)[:, :nb])
        out["rgb"] = blend(torch.clamp_min(raw + SH_OFFSET, 0.0))
    if features is not None:
        out["features"] = blend(features.to(dt)[None].expand(r, n, features.shape[1]))
    sign = torch.where(dn < 0, torch.ones_like(dn), -torch.ones_like(dn))
    out["normal"] = blend(sign[..., None] * nrm[None])
    out["depth"] = blend(t[..., None])[:, 0]
    out["alpha"] = torch.where(terminated, torch.ones_like(trans), 1.0 - trans)
    out["transmittance"] = 1.0 - out["alpha"]
    out["num_hits"] = processed.sum(1)
    out["terminated"] = terminated
    return out

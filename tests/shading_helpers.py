"""Input factories and a χ² helper shared by the shading tests and benchmarks."""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy import stats

from irgspp.shading.sampling import frame_from_normal


def random_gbuffer(
    p: int, seed: int, rough=(0.0, 1.0), metal=(0.0, 1.0), backfacing: float = 0.0, dtype=torch.float32
):
    """Random shading points: dict of normal, wo [p,3] (unit), albedo [p,3], roughness, metallic [p].

    backfacing: fraction of points whose view direction is below the surface."""
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(p, 3, generator=g, dtype=torch.float64), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(p, 3, generator=g, dtype=torch.float64), dim=-1)
    v = torch.where(((v * n).sum(-1, keepdim=True) < 0), -v, v)
    nb = int(round(backfacing * p))
    if nb:
        v[:nb] = -v[:nb]
    r = rough[0] + (rough[1] - rough[0]) * torch.rand(p, generator=g, dtype=torch.float64)
    m = metal[0] + (metal[1] - metal[0]) * torch.rand(p, generator=g, dtype=torch.float64)
    a = torch.rand(p, 3, generator=g, dtype=torch.float64)
    return {
        "normal": n.to(dtype),
        "wo": v.to(dtype),
        "albedo": a.to(dtype),
        "roughness": r.to(dtype),
        "metallic": m.to(dtype),
    }


def cone_chi2(
    dirs: torch.Tensor,
    pdf_fn,
    axis,
    theta_max: float,
    n_s: int = 12,
    n_phi: int = 16,
    sub: int = 32,
    valid=None,
):
    """χ² p-value of sample directions [N,3] against density pdf_fn(dirs [...,3] float64) -> [...]
    over bins around ``axis`` within angle γ <= theta_max, plus one bin for the rest (directions
    outside the cone and invalid samples, expected mass 1 - Σ inside).

    Bins are uniform in (s, φ) with γ = theta_max·s², which resolves a peak at the axis (narrow
    GGX lobes) without missing the tails; expected counts use a sub x sub midpoint rule with
    dω = sin γ · 2 theta_max s ds dφ. Returns (p-value, integral of pdf inside the cone)."""
    axis = torch.as_tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    t, b = frame_from_normal(axis)
    d = dirs.double()
    gam = torch.acos((d @ axis).clamp(-1, 1)).numpy()
    ph = np.arctan2((d @ b).numpy(), (d @ t).numpy()) % (2 * math.pi)
    inside = gam <= theta_max
    if valid is not None:  # invalid samples (pdf 0) belong to the remainder bin
        inside &= valid.numpy()
    si = np.clip((np.sqrt(np.clip(gam / theta_max, 0, 1)) * n_s).astype(int), 0, n_s - 1)
    pi = np.clip((ph / (2 * math.pi) * n_phi).astype(int), 0, n_phi - 1)
    obs = np.zeros(n_s * n_phi + 1)
    np.add.at(obs, np.where(inside, si * n_phi + pi, n_s * n_phi), 1)
    k_s, k_p = n_s * sub, n_phi * sub
    ss = (torch.arange(k_s, dtype=torch.float64) + 0.5) / k_s
    pp = (torch.arange(k_p, dtype=torch.float64) + 0.5) / k_p * 2 * math.pi
    S, PH = torch.meshgrid(ss, pp, indexing="ij")
    G = theta_max * S * S
    sg = torch.sin(G)
    w = (
        (sg * torch.cos(PH))[..., None] * t
        + (sg * torch.sin(PH))[..., None] * b
        + torch.cos(G)[..., None] * axis
    )
    dens = pdf_fn(w).double() * sg * (2 * theta_max * S) * (1.0 / k_s) * (2 * math.pi / k_p)
    exp_in = dens.reshape(n_s, sub, n_phi, sub).sum(dim=(1, 3)).reshape(-1).numpy()
    mass = float(exp_in.sum())
    expected = np.append(exp_in, max(1.0 - mass, 0.0)) * len(d)
    # Pool bins with small expectation (standard χ² validity), then test.
    small = expected < 5
    o = np.append(obs[~small], obs[small].sum())
    e = np.append(expected[~small], expected[small].sum())
    if e[-1] == 0 and o[-1] > 0:
        return 0.0, mass
    # No renormalisation: a pdf with the wrong scale must fail. chisquare needs equal sums, so
    # the quadrature's rounding is absorbed by the pooled remainder bin.
    e[-1] += o.sum() - e.sum()
    if e[-1] < 0:
        return 0.0, mass
    keep = e > 0
    return float(stats.chisquare(o[keep], e[keep]).pvalue), mass

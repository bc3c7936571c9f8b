"""Expected error of the env-only shading estimators, shared by tests/test_mis.py and
benchmarks/error_vs_time.py.

Why not just an empirical RMSE: under a sun-dominated map the errors of every estimator are
heavy-tailed, both across pixels (a few shading points reflect the sun inside their glossy lobe
and carry almost all of the squared error) and, for the stratified baseline, across seeds (a
uniform sample rarely lands on sun ∩ lobe, but when it does its value is enormous). An RMSE over
a few hundred pixels x one seed then lands far below its expectation most of the time; P=4096
pixels x R=32 seeds still gave RMSE(MIS)/RMSE(stratified) anywhere in 0.02-0.47 (see the report
of wip/mis).

What matters is the expected MSE over the material distribution, E_p[Var_p] (the estimators are
unbiased, tests/test_mis.py), and each pixel's variance has a closed form as integrals over
directions of g = f·cos θi·L (per colour channel):

- MIS (balance heuristic, counts n_k, pdfs p_k, w = 1/Σ_k n_k p_k), independent samples:
      Var = ∫ g² w dω - Σ_k n_k μ_k²,        μ_k = ∫ p_k g w dω
  (Σ_k n_k Var_{p_k}[g w] = ∫ g² w² Σ_k n_k p_k - Σ_k n_k μ_k²); cosine-only is counts (n, 0, 0).
- Stratified uniform hemisphere, n strata S_j of area 2π/n, one uniform sample each:
      Var = (2π/n) ∫_H g² dω - Σ_j I_j²,     I_j = ∫_{S_j} g dω.

``expected_variance`` estimates these integrals per pixel with a large MIS "probe" (the native
per-sample dump, two independent seeds so that products of integrals are unbiased:
μ_k^(1) μ_k^(2), I_j^(1) I_j^(2)). The probe's per-sample terms are bounded where the estimators
are not (its density follows the sun and the lobe), so a few hundred probe samples pin each
pixel's variance down far better than thousands of repetitions would. What remains random is
which pixels were drawn: ``bootstrap`` resamples pixels for confidence intervals.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from irgspp.constants import MIN_PDF
from irgspp.shading.native import mis_sample_debug
from irgspp.shading.sampling import frame_from_normal, strata_grid


def mis_counts(n: int) -> tuple[int, int, int]:
    """The paper's 2 : 1 : 1 split (256/128/128, 16/8/8, 8/4/4) of Nr samples."""
    return (n // 2, n // 4, n - n // 2 - n // 4)


def _mis_unit_variance(probes, fractions: Sequence[float]) -> Tensor:
    """n · Var of the balance-heuristic estimator with counts n·fractions (exactly 1/n-scaling:
    w and μ_k are ∝ 1/n), per pixel and channel [p, 3], from the two probes."""
    terms = []
    for pr in probes:
        pdf, g, wp = pr["pdf"], pr["g"], pr["wp"]
        f = torch.tensor([float(c) for c in fractions], dtype=pdf.dtype, device=pdf.device)
        den = pdf @ f
        w = torch.where(
            den >= MIN_PDF, 1.0 / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(den)
        )
        gw = g * (w * wp).unsqueeze(-1)  # Σ_s gw = ∫ g w dω (the probe's weights wp = 1 / q)
        a = (g * gw).sum(1)  # ∫ g² w
        mu = torch.bmm(gw.transpose(1, 2), pdf)  # [p, 3 (channel), 3 (strategy)]: μ_k = ∫ p_k g w
        terms.append((a, mu))
    (a1, m1), (a2, m2) = terms
    return 0.5 * (a1 + a2) - (m1 * m2 * f).sum(-1)


def _local(dirs: Tensor, normal: Tensor) -> Tensor:
    """Probe directions [p, S, 3] in each pixel's (t, b, n) frame (the estimators' frame)."""
    nn = torch.nn.functional.normalize(normal.double(), dim=-1)
    t, b = frame_from_normal(nn)
    return torch.bmm(dirs, torch.stack((t, b, nn), dim=-1))


def _stratified_variance(probes, n: int) -> Tensor:
    """Var [p, 3] of the n-strata uniform-hemisphere estimator, from the two probes."""
    nt, nphi = strata_grid(n)
    sums = []
    for pr in probes:
        # z < 0 (g = 0 there) is clamped into a valid stratum; truncation = floor for z, φ >= 0.
        j = (pr["z"] * nt).long().clamp_(0, nt - 1) * nphi + (pr["u"] * nphi).long().clamp_(0, nphi - 1)
        ij = torch.zeros(pr["gq"].shape[0], n, 3, dtype=pr["gq"].dtype, device=pr["gq"].device)
        sums.append(ij.scatter_add_(1, j.unsqueeze(-1).expand_as(pr["gq"]), pr["gq"]))  # I_j
    sq = 0.5 * (probes[0]["g2"] + probes[1]["g2"])  # ∫_H g² dω
    return (2 * math.pi / n) * sq - (sums[0] * sums[1]).sum(1)


def expected_variance(
    gb: dict,
    env,
    sampler,
    nrs: Sequence[int],
    probe: Sequence[int] = (256, 128, 128),
    seeds: tuple[int, int] = (90_001, 90_002),
    chunk: int = 512,
) -> dict[str, Tensor]:
    """Per-pixel expected squared error (= variance) of MIS (mis_counts(n)), cosine-only (n, 0, 0)
    and stratified (n strata) for every n in nrs, averaged over the colour channels.

    gb: G-buffer dict (normal, wo, albedo [P, 3], roughness, metallic [P]) float32 on env's device;
    probe: counts of each of the two independent probe passes. Returns {"MIS", "cosine",
    "stratified"} -> float64 [len(nrs), P] on gb's device (unbiased per pixel, so a value may be
    slightly < 0), plus "value" [P] (the probe's estimate of the pixel's radiance, channel mean).
    """
    P = gb["normal"].shape[0]
    dev = gb["normal"].device
    out = {
        k: torch.zeros(len(nrs), P, dtype=torch.float64, device=dev) for k in ("MIS", "cosine", "stratified")
    }
    value = torch.zeros(P, dtype=torch.float64, device=dev)
    for p0 in range(0, P, chunk):
        sl = slice(p0, min(P, p0 + chunk))
        g_sl = {k: v[sl].contiguous() for k, v in gb.items()}
        probes = []
        for s in seeds:
            d = mis_sample_debug(**g_sl, envmap=env, counts=probe, seed=s, sampler=sampler, pixel_offset=p0)
            g = d["fcos"].double() * d["radiance"].double()  # [p, S, 3]
            wp = d["weight"].double()  # 1 / Σ_k M_k p_k of the probe, 0 for invalid samples
            loc = _local(d["dir"].double(), g_sl["normal"])
            gq = g * wp.unsqueeze(-1)  # Σ_s gq = ∫ g dω
            probes.append(
                {
                    "pdf": d["pdf"].double(),
                    "g": g,
                    "wp": wp,
                    "gq": gq,
                    "g2": (g * gq).sum(1),
                    "z": loc[..., 2].float(),
                    # φ / 2π in [0, 1), as the stratified sampler's second coordinate
                    "u": torch.remainder(torch.atan2(loc[..., 1], loc[..., 0]).float() / (2 * math.pi), 1.0),
                }
            )
        value[sl] = 0.5 * sum(pr["gq"].sum(1).mean(-1) for pr in probes)
        unit = {}
        for i, n in enumerate(nrs):
            for name, cnt in (("MIS", mis_counts(n)), ("cosine", (n, 0, 0))):
                key = tuple(c / n for c in cnt)
                if key not in unit:
                    unit[key] = _mis_unit_variance(probes, key).mean(-1)
                out[name][i, sl] = unit[key] / n
            out["stratified"][i, sl] = _stratified_variance(probes, n).mean(-1)
    out["value"] = value
    return out


_RESAMPLES: dict = {}


def _resample_weights(P: int, n_boot: int, seed: int, dev) -> list[Tensor]:
    """Pixel multiplicities of n_boot resamples of P pixels, float32 [b, P] batches on dev
    (cached; drawn with a generator of dev seeded with seed)."""
    key = (P, n_boot, seed, str(dev))
    if key not in _RESAMPLES:
        if len(_RESAMPLES) > 4:
            _RESAMPLES.clear()
        g = torch.Generator(device=dev).manual_seed(seed)
        batch = int(max(1, min(n_boot, 2**24 // P)))
        out = []
        for b0 in range(0, n_boot, batch):
            b = min(batch, n_boot - b0)
            idx = torch.randint(0, P, (b, P), generator=g, device=dev)
            ones = torch.ones(b, P, device=dev)
            out.append(torch.zeros(b, P, device=dev).scatter_add_(1, idx, ones))
        _RESAMPLES[key] = out
    return _RESAMPLES[key]


def bootstrap(
    stat,
    arrays: Sequence[Tensor],
    mask: Tensor | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
):
    """Percentile bootstrap over pixels of a statistic of pixel means.

    arrays: [..., P] tensors on one device, resampled together (paired: the same pixels for all);
    stat(*means) -> [...], with means[i] the mean of arrays[i] over the pixels (in ``mask`` [P]
    bool, if given: a subset of the population, whose size then varies between resamples, as a
    domain estimate should). A resample's means come from its pixel multiplicities (no
    [..., n_boot, P] gather), and resamples of one population are shared by all its subsets.
    Returns (point, lo, hi), each [...] on the arrays' device.
    """
    P = arrays[0].shape[-1]
    dev = arrays[0].device
    m = torch.ones(P, dtype=torch.float64, device=dev) if mask is None else mask.to(dev, torch.float64)
    xs = [a.double() * m for a in arrays]
    reps = []
    for w in _resample_weights(P, n_boot, seed, dev):
        w = w.double()
        cnt = w @ m  # [b] pixels of the subset in each resample
        reps.append(stat(*(x @ w.T / cnt for x in xs)))  # [..., b]
    r = torch.cat(reps, dim=-1)
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=r.dtype, device=dev)
    lo, hi = torch.quantile(r, q, dim=-1)
    return stat(*(x.sum(-1) / m.sum() for x in xs)), lo, hi


def rmse(mean_sq: Tensor) -> Tensor:
    """RMSE from a mean squared error (for ``bootstrap``)."""
    return mean_sq.clamp_min(0).sqrt()


def rmse_ratio(mean_num: Tensor, mean_den: Tensor) -> Tensor:
    """sqrt(mean num / mean den), from the two pixel means (for ``bootstrap``)."""
    return (mean_num / mean_den).clamp_min(0).sqrt()


def material_subsets(gb: dict, sun: Tensor) -> dict[str, Tensor]:
    """Named boolean pixel masks of a G-buffer dict (normal, wo, roughness, metallic) for reporting
    error ratios per material / geometry subset; ``sun`` [3] is the map's brightest direction."""
    n, v = gb["normal"].double(), gb["wo"].double()
    r, m = gb["roughness"], gb["metallic"]
    sun = sun.to(n.device, n.dtype)
    refl = 2 * (n * v).sum(-1, keepdim=True) * n - v
    ang = torch.rad2deg(torch.acos((refl @ sun).clamp(-1, 1)))
    nv = (n * v).sum(-1)
    return {
        "all": torch.ones_like(r, dtype=torch.bool),
        "r < 0.05": r < 0.05,
        "0.05 <= r < 0.1": (r >= 0.05) & (r < 0.1),
        "r >= 0.1": r >= 0.1,
        "metallic < 0.1": m < 0.1,
        "metallic > 0.9": m > 0.9,
        "n.v < 0.2": nv < 0.2,
        "n.v > 0.8": nv > 0.8,
        "sun above the horizon": n @ sun > 0,
        "sun below the horizon": n @ sun <= 0,
        "reflection within 10 deg of the sun": ang < 10,
        "reflection > 30 deg from the sun": ang > 30,
        "normal facing down": n[:, 2] < 0,
    }

"""Native (C++/CUDA) env-only shading: the MIS estimator, the stratified baseline and a
per-sample dump, running the header code of ``csrc/include/irgspp/mis.h`` (forward only).

They draw the same random stream as ``mis.mis_estimate`` / ``mis.stratified_estimate`` with
``pixel = pixel_offset + arange(P)`` and agree with them per sample to float32 rounding.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .._native import native_op
from .mis import _check_gbuffer, check_counts
from .sampling import strata_grid

__all__ = ["shade_env_mis", "shade_env_stratified", "mis_sample_debug"]


def _check(normal, wo, albedo, roughness, metallic, envmap, seed, pixel_offset) -> None:
    from ..envmap import EnvMap

    batch = _check_gbuffer(normal, wo, albedo, roughness, metallic)  # types, shapes, devices
    if len(batch) != 1:
        raise ValueError(f"normal must have shape [P, 3], got {list(normal.shape)}")
    for name, x in (
        ("normal", normal),
        ("wo", wo),
        ("albedo", albedo),
        ("roughness", roughness),
        ("metallic", metallic),
    ):
        if x.dtype != torch.float32:
            raise TypeError(f"{name} must be float32, got {x.dtype}")
    if not isinstance(envmap, EnvMap):
        raise TypeError(f"envmap must be an EnvMap, got {type(envmap).__name__}")
    if envmap.device != normal.device:
        raise ValueError(f"envmap is on {envmap.device} but normal is on {normal.device}")
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise ValueError(f"seed must be an int in [0, 2^32), got {seed!r}")
    if not (isinstance(pixel_offset, int) and pixel_offset >= 0):
        raise ValueError(f"pixel_offset must be an int >= 0, got {pixel_offset!r}")


def _args(normal, wo, albedo, roughness, metallic, envmap, counts, seed, sampler, pixel_offset):
    _check(normal, wo, albedo, roughness, metallic, envmap, seed, pixel_offset)
    nc, ng, nl = check_counts(counts)
    if sampler is None:
        sampler = envmap.sampler()
    env = envmap.data.detach().float()
    return (
        normal.detach(),
        wo.detach(),
        albedo.detach(),
        roughness.detach(),
        metallic.detach(),
        env,
        sampler.marginal_cdf,
        sampler.conditional_cdf,
        sampler.cell_table,
        bool(sampler.is_uniform),
        nc,
        ng,
        nl,
        seed,
        pixel_offset,
    )


def shade_env_mis(
    normal: Tensor,
    wo: Tensor,
    albedo: Tensor,
    roughness: Tensor,
    metallic: Tensor,
    envmap,
    counts: Sequence[int],
    seed: int,
    sampler=None,
    pixel_offset: int = 0,
) -> Tensor:
    """Native balance-heuristic MIS under an unoccluded env map, [P, 3] float32.

    normal, wo, albedo: [P, 3] float32 (world normal, direction toward the viewer, base colour);
    roughness, metallic: [P] float32; envmap: EnvMap on the same device; counts: (n_cos, n_ggx,
    n_light); seed: int in [0, 2^32); sampler: envmap's EnvSampler (built if None; pass it to
    reuse its tables); pixel_offset: RNG id of row 0. No autograd (inputs are detached).
    """
    a = _args(normal, wo, albedo, roughness, metallic, envmap, counts, seed, sampler, pixel_offset)
    return native_op("shade_env_mis", normal.device)(*a)


def shade_env_stratified(
    normal: Tensor,
    wo: Tensor,
    albedo: Tensor,
    roughness: Tensor,
    metallic: Tensor,
    envmap,
    n_samples: int,
    seed: int,
    pixel_offset: int = 0,
) -> Tensor:
    """Native stratified uniform-hemisphere baseline (mis.stratified_estimate), [P, 3] float32."""
    _check(normal, wo, albedo, roughness, metallic, envmap, seed, pixel_offset)
    strata_grid(n_samples)  # validates n_samples
    return native_op("shade_env_stratified", normal.device)(
        normal.detach(),
        wo.detach(),
        albedo.detach(),
        roughness.detach(),
        metallic.detach(),
        envmap.data.detach().float(),
        n_samples,
        seed,
        pixel_offset,
    )


def mis_sample_debug(
    normal: Tensor,
    wo: Tensor,
    albedo: Tensor,
    roughness: Tensor,
    metallic: Tensor,
    envmap,
    counts: Sequence[int],
    seed: int,
    sampler=None,
    pixel_offset: int = 0,
) -> dict[str, Tensor]:
    """Every sample of the native estimator: a dict like ``mis.mis_samples`` with keys ``dir``,
    ``pdf`` [P, S, 3], ``fcos``, ``radiance``, ``contrib`` [P, S, 3] and ``weight`` [P, S]."""
    a = _args(normal, wo, albedo, roughness, metallic, envmap, counts, seed, sampler, pixel_offset)
    d, pdf, fcos, rad, w, c = native_op("mis_sample_debug", normal.device)(*a)
    return {"dir": d, "pdf": pdf, "fcos": fcos, "radiance": rad, "weight": w, "contrib": c}

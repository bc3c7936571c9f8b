"""Monte Carlo estimators of the rendering equation at G-buffer points (paper Eq. 5-6).

``mis_estimate`` is the balance-heuristic MIS estimator of Eq. 6 over three strategies with
per-pixel counts (n_cos, n_ggx, n_light): cosine-weighted hemisphere, GGX visible normals
(Heitz 2018) and light (environment-map) sampling. With the balance heuristic each sample x,
whichever strategy drew it, contributes

    f(ωo, x) |cos θx| · L(x) V(x) / Σ_k n_k p_k(x),

so the estimate is the plain sum over the S = n_cos + n_ggx + n_light samples. The weight
1/Σ_k n_k p_k is detached from autograd (DESIGN.md), and so are the sampled directions and pdfs:
gradients flow to the materials through f·cos and to the light through the callback, which is
the unbiased gradient of the integral for fixed samples. An invalid sample (its own pdf 0, or
Σ n_k p_k < MIN_PDF) contributes exactly 0 with weight 0.

Incident light is a callback ``light(dirs) -> (radiance, visibility)``: dirs [..., S, 3] world
unit directions; radiance [..., S, 3]; visibility [..., S] in [0, 1]. Env-only shading uses
``env_light(envmap)``; 2D Gaussian ray tracing and mesh tracing plug in the same way.

Random numbers: sample s of pixel p uses ``rng.uniform(seed, p, s, 0|1)``; samples
0..n_cos-1 are cosine, then GGX, then light. The native op ``shade_env_mis`` (csrc/shading)
draws the identical stream, so the two agree per sample.

``stratified_estimate`` is the IRGS-style baseline: stratified uniform hemisphere samples.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from ..constants import MIN_PDF, TWO_PI
from ..numerics import safe_normalize
from .bsdf import FixedDirs, eval_bsdf_fixed_dirs, fixed_dirs, ggx_alpha
from .rng import uniform_block
from .sampling import (
    cosine_dir,
    frame_from_normal,
    ggx_vndf_dir,
    pdf_cosine,
    pdf_ggx_vndf,
    stratified_uniform_hemisphere,
    to_local,
    to_world,
    unit_z_like,
)

__all__ = [
    "LightFn",
    "env_light",
    "mis_samples",
    "mis_estimate",
    "mis_halves",
    "stratified_estimate",
    "check_counts",
]

LightFn = Callable[[Tensor], tuple[Tensor, Tensor]]


def env_light(envmap) -> LightFn:
    """Callback for an unoccluded environment map: dirs [..., S, 3] -> (envmap.lookup(dirs), ones)."""

    def light(dirs: Tensor) -> tuple[Tensor, Tensor]:
        return envmap.lookup(dirs), torch.ones(dirs.shape[:-1], dtype=dirs.dtype, device=dirs.device)

    return light


def check_counts(counts: Sequence[int]) -> tuple[int, int, int]:
    """Validate (n_cos, n_ggx, n_light): three ints >= 0 with a positive sum."""
    if not isinstance(counts, (tuple, list)) or len(counts) != 3:
        raise ValueError(f"counts must be (n_cos, n_ggx, n_light), got {counts!r}")
    if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts):
        raise ValueError(f"counts must be integers >= 0, got {counts!r}")
    if sum(counts) == 0:
        raise ValueError("counts must have a positive sum")
    return int(counts[0]), int(counts[1]), int(counts[2])


def _check_gbuffer(normal, wo, albedo, roughness, metallic) -> tuple[int, ...]:
    for name, x in (
        ("normal", normal),
        ("wo", wo),
        ("albedo", albedo),
        ("roughness", roughness),
        ("metallic", metallic),
    ):
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if not x.is_floating_point():
            raise TypeError(f"{name} must be floating point, got {x.dtype}")
    batch = tuple(normal.shape[:-1])
    for name, x in (("normal", normal), ("wo", wo), ("albedo", albedo)):
        if x.dim() < 1 or x.shape[-1] != 3 or tuple(x.shape[:-1]) != batch:
            raise ValueError(f"{name} must have shape [..., 3] = {list(batch) + [3]}, got {list(x.shape)}")
    for name, x in (("roughness", roughness), ("metallic", metallic)):
        if tuple(x.shape) != batch:
            raise ValueError(f"{name} must have shape [...] = {list(batch)}, got {list(x.shape)}")
    dev = normal.device
    for name, x in (("wo", wo), ("albedo", albedo), ("roughness", roughness), ("metallic", metallic)):
        if x.device != dev:
            raise ValueError(f"{name} is on {x.device} but normal is on {dev}")
    return batch


def _pixel_ids(pixel: Tensor | None, batch: tuple[int, ...], device) -> Tensor:
    if pixel is None:
        n = 1
        for b in batch:
            n *= b
        return torch.arange(n, device=device, dtype=torch.int64).reshape(batch)
    if not isinstance(pixel, Tensor) or pixel.is_floating_point() or tuple(pixel.shape) != batch:
        raise ValueError(
            f"pixel must be an integer tensor of shape {list(batch)}, got {getattr(pixel, 'shape', pixel)}"
        )
    return pixel.to(device=device, dtype=torch.int64)


def _uniforms(seed: int, pixel: Tensor, s0: int, s1: int) -> Tensor:
    """u [..., s1 - s0, 2] for samples s0..s1-1 of each pixel (dimensions 0 and 1)."""
    return uniform_block(seed, pixel, s0, s1, 2)


def _light_dirs(light_sampler, u: Tensor) -> Tensor:
    """Directions [..., S, 3] float32 of the light strategy: ``sample_dirs(u)`` where the sampler
    has it (an EnvSampler: no pdf or radiance computed that the estimator would throw away),
    else ``sample(u)[0]``."""
    fn = getattr(light_sampler, "sample_dirs", None)
    d = fn(u) if fn is not None else light_sampler.sample(u)[0]
    return d.to(torch.float32)


def _shading_frame(normal: Tensor, wo: Tensor):
    n = normal.detach().float()
    z = unit_z_like(n)  # safe_normalize's default fallback, without building it per call
    n = safe_normalize(n, z)
    v = safe_normalize(wo.detach().float(), z)
    t, b = frame_from_normal(n)
    wo_l = to_local(v, t, b, n)
    return n, t, b, wo_l


def _reference_directions(normal, wo, roughness, light_sampler, counts, seed, pix, alpha, grad_r):
    """The torch sampling block of mis_samples: (dirs, local dirs, pdfs, weights, local wo [..., 1, 3],
    the fixed_dirs factors)."""
    nc, ng, nl = counts
    n, t, b, wo_l = _shading_frame(normal, wo)
    alpha_d = ggx_alpha(roughness.detach().float())
    nE, tE, bE, woE = n.unsqueeze(-2), t.unsqueeze(-2), b.unsqueeze(-2), wo_l.unsqueeze(-2)
    # All uniforms of the estimator in one pass; each strategy takes its block of samples.
    u = _uniforms(seed, pix, 0, nc + ng + nl)
    loc = []
    if nc:
        loc.append(cosine_dir(u[..., :nc, :]))
    if ng:
        loc.append(ggx_vndf_dir(woE, alpha_d.unsqueeze(-1), u[..., nc : nc + ng, :]))
    wi_l = wi_w = None
    if loc:
        wi_l = torch.cat(loc, dim=-2) if len(loc) > 1 else loc[0]
        wi_w = to_world(wi_l, tE, bE, nE)
    if nl:
        dl = _light_dirs(light_sampler, u[..., nc + ng :, :])
        ll = to_local(dl, tE, bE, nE)
        wi_l = ll if wi_l is None else torch.cat((wi_l, ll), dim=-2)
        wi_w = dl if wi_w is None else torch.cat((wi_w, dl), dim=-2)
    p_cos = pdf_cosine(wi_l)
    # The direction factors of f·cos, computed once; with float32 roughness (alpha == alpha_d)
    # they also give the GGX pdf of every sample.
    shared = alpha.dtype == alpha_d.dtype
    fd = fixed_dirs(woE, wi_l, alpha, with_grad=grad_r, with_pdf=shared)
    p_ggx = fd.pdf_ggx if shared else pdf_ggx_vndf(woE, wi_l, alpha_d.unsqueeze(-1))
    p_light = light_sampler.pdf(wi_w).to(torch.float32) if nl else torch.zeros_like(p_cos)
    pdfs = torch.stack((p_cos, p_ggx, p_light), dim=-1)
    own = torch.cat(
        (p_cos[..., :nc], p_ggx[..., nc : nc + ng], p_light[..., nc + ng :]),
        dim=-1,
    )
    denom = (float(nc) * p_cos + float(ng) * p_ggx) + float(nl) * p_light
    ok = (own > 0) & (denom >= MIN_PDF)
    weight = torch.where(ok, 1.0 / torch.where(ok, denom, 1.0), 0.0)
    return wi_w, wi_l, pdfs, weight, woE, fd


def _native_directions(normal, wo, roughness, light_sampler, counts, seed, pix, batch):
    """mis_directions: (dirs, local dirs, pdfs, weights) [..., S, ·] and the f·cos direction
    factors (FixedDirs, computed in the kernel from the same float32 operations as fixed_dirs)."""
    from .._native import native_op

    nc, ng, nl = counts
    for name, x in (("normal", normal), ("wo", wo), ("roughness", roughness)):
        if x.dtype != torch.float32:
            raise TypeError(f"{name}: the native backend takes float32 (the reference any), got {x.dtype}")
    if nl:
        from ..envmap import EnvSampler

        if not isinstance(light_sampler, EnvSampler):
            raise TypeError(
                f"backend='native' samples the light with an EnvSampler, got {type(light_sampler).__name__}"
            )
        env = light_sampler.envmap.data.detach().float()
        marg, cond = light_sampler.marginal_cdf, light_sampler.conditional_cdf
        cells = light_sampler.cell_table
        uniform = light_sampler.uniform_flag  # on the device: the kernel reads it, no host sync
    else:  # tables of the right shapes, never read
        env = torch.zeros(1, 1, 3, device=normal.device)
        marg, cond = torch.zeros(3, device=normal.device), torch.zeros(2, 2, device=normal.device)
        cells = torch.zeros(2, 5, device=normal.device)
        uniform = torch.ones((), dtype=torch.bool, device=normal.device)
    S = nc + ng + nl
    d, loc, pdf, w, _, fac = native_op("mis_directions", normal.device)(
        normal.detach().reshape(-1, 3),
        wo.detach().reshape(-1, 3),
        roughness.detach().reshape(-1),
        env,
        marg,
        cond,
        cells,
        uniform,
        nc,
        ng,
        nl,
        seed,
        pix.reshape(-1),
    )
    zd, scal, sw, dscal = fac.reshape(*batch, S, 4).unbind(-1)
    return (
        d.reshape(*batch, S, 3),
        loc.reshape(*batch, S, 3),
        pdf.reshape(*batch, S, 3),
        w.reshape(*batch, S),
        FixedDirs(zd, scal, sw, dscal, None),
    )


def mis_samples(
    normal: Tensor,
    wo: Tensor,
    albedo: Tensor,
    roughness: Tensor,
    metallic: Tensor,
    light: LightFn,
    counts: Sequence[int],
    seed: int,
    light_sampler=None,
    pixel: Tensor | None = None,
    lobes: str = "all",
    backend: str = "reference",
) -> dict[str, Tensor]:
    """Every sample of the MIS estimator, for tests and diagnostics (``mis_estimate`` sums them).

    normal, wo: [..., 3] world unit normal and direction toward the viewer (re-normalised,
    detached); albedo [..., 3]; roughness, metallic [...]; light: see the module docstring;
    counts: (n_cos, n_ggx, n_light); seed: int in [0, 2^32); light_sampler: an object with
    ``sample(u [..., 2]) -> (dirs, pdf, ...)`` and ``pdf(dirs) -> [...]`` (an EnvSampler; its
    ``sample_dirs(u)`` is used where present), required when n_light > 0; pixel: integer [...]
    RNG pixel ids (default: flat index; hashed as 64-bit patterns, see rng.uniform_block);
    lobes: "all", "diffuse" or "specular" (which part of f·cos is integrated; sampling unchanged).
    backend: "reference" (torch ops) or "native": the directions, pdfs and weights from one
    C++/CUDA kernel (``mis_directions``: the same RNG stream and formulas, equal to float32
    rounding; float32 inputs, an EnvSampler as light_sampler); f·cos, the light callback and
    the gradients are the same code either way.

    Returns a dict of [..., S, ·] tensors (S = sum(counts)): ``dir`` world directions [..., S, 3],
    ``local`` the same in the (t, b, n) frame, ``pdf`` [..., S, 3] (cosine, GGX, light pdfs at
    the sample), ``fcos`` [..., S, 3] f·cos θi, ``radiance`` [..., S, 3], ``visibility`` [..., S],
    ``weight`` [..., S] = 1/Σ n_k p_k (detached, 0 if invalid), ``contrib`` [..., S, 3].
    """
    batch = _check_gbuffer(normal, wo, albedo, roughness, metallic)
    nc, ng, nl = check_counts(counts)
    if lobes not in ("all", "diffuse", "specular"):
        raise ValueError(f"lobes must be 'all', 'diffuse' or 'specular', got {lobes!r}")
    if nl > 0 and light_sampler is None:
        raise ValueError("counts has n_light > 0 but no light_sampler was given")
    if backend not in ("reference", "native"):
        raise ValueError(f"backend: expected 'reference' or 'native', got {backend!r}")
    dev = normal.device
    pix = _pixel_ids(pixel, batch, dev)
    alpha = ggx_alpha(roughness.detach()).unsqueeze(-1)
    grad_r = roughness.requires_grad and lobes != "diffuse"
    if backend == "native":
        wi_w, wi_l, pdfs, weight, fd = _native_directions(
            normal, wo, roughness, light_sampler, (nc, ng, nl), seed, pix, batch
        )
        if not grad_r:
            fd.dscal = None
    else:
        wi_w, wi_l, pdfs, weight, woE, fd = _reference_directions(
            normal, wo, roughness, light_sampler, (nc, ng, nl), seed, pix, alpha, grad_r
        )

    # The sampled directions are constants: f·cos with its closed-form backward to the materials.
    fcos = eval_bsdf_fixed_dirs(
        fd, albedo.unsqueeze(-2), roughness.unsqueeze(-1), metallic.unsqueeze(-1), lobes
    )
    radiance, vis = light(wi_w)
    if tuple(radiance.shape) != tuple(wi_w.shape) or tuple(vis.shape) != tuple(wi_w.shape[:-1]):
        raise ValueError(
            f"light(dirs [{list(wi_w.shape)}]) must return radiance {list(wi_w.shape)} and visibility "
            f"{list(wi_w.shape[:-1])}, got {list(radiance.shape)} and {list(vis.shape)}"
        )
    contrib = fcos * (radiance * (vis * weight).unsqueeze(-1))
    # A zero weight must give exactly 0 even if the callback returned Inf for that direction.
    contrib = torch.where((weight > 0).unsqueeze(-1), contrib, 0.0)
    return {
        "dir": wi_w,
        "local": wi_l,
        "pdf": pdfs,
        "fcos": fcos,
        "radiance": radiance,
        "visibility": vis,
        "weight": weight,
        "contrib": contrib,
    }


def mis_estimate(
    normal: Tensor,
    wo: Tensor,
    albedo: Tensor,
    roughness: Tensor,
    metallic: Tensor,
    light: LightFn,
    counts: Sequence[int],
    seed: int,
    light_sampler=None,
    pixel: Tensor | None = None,
    lobes: str = "all",
    backend: str = "reference",
) -> Tensor:
    """Balance-heuristic MIS estimate of outgoing radiance, [..., 3] (arguments: mis_samples).

    Differentiable w.r.t. albedo, roughness, metallic (through f·cos) and whatever the light
    callback's radiance depends on (e.g. an env map being learned); normal and wo are constants.
    """
    out = mis_samples(
        normal, wo, albedo, roughness, metallic, light, counts, seed, light_sampler, pixel, lobes, backend
    )
    return out["contrib"].sum(dim=-2)


def mis_halves(contrib: Tensor, counts: Sequence[int]) -> tuple[Tensor, Tensor]:
    """Two independent, unbiased estimates from the samples of one MIS estimate.

    contrib [..., S, 3] as ``mis_samples`` returns it (S = sum(counts), the techniques' samples
    one block after another); each technique with n_t > 0 samples needs n_t >= 2. Half A takes
    the even-numbered samples of each block, half B the odd ones, each scaled by n_t / (its share):
    the balance-heuristic weights 1 / sum_k n_k p_k partition the integrand whatever number of
    samples each technique actually spends, so both halves estimate the same integral as the full
    sum, from disjoint, independently drawn samples. With every n_t even, (A + B) / 2 is the full
    estimate. Returns (A, B), each [..., 3].
    """
    nc, ng, nl = check_counts(counts)
    if contrib.shape[-2] != nc + ng + nl:
        raise ValueError(
            f"contrib has {contrib.shape[-2]} samples, counts {tuple(counts)} sum to {nc + ng + nl}"
        )
    if any(n == 1 for n in (nc, ng, nl)):
        raise ValueError(f"mis_halves needs 0 or >= 2 samples per technique, got counts {tuple(counts)}")
    halves = []
    for parity in (0, 1):
        total = None
        start = 0
        for n in (nc, ng, nl):
            if n:
                part = contrib[..., start + parity : start + n : 2, :]
                term = part.sum(-2) * (n / part.shape[-2])
                total = term if total is None else total + term
            start += n
        halves.append(total)
    return halves[0], halves[1]


def stratified_estimate(
    normal: Tensor,
    wo: Tensor,
    albedo: Tensor,
    roughness: Tensor,
    metallic: Tensor,
    light: LightFn,
    n_samples: int,
    seed: int,
    pixel: Tensor | None = None,
) -> Tensor:
    """Baseline: stratified uniform-hemisphere estimate (1/n) Σ f·cos·L·V / (1/2π), [..., 3].

    Strata: ``sampling.strata_grid(n_samples)`` over (cos θ, φ), one jittered sample each.
    """
    batch = _check_gbuffer(normal, wo, albedo, roughness, metallic)
    if not isinstance(n_samples, int) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    pix = _pixel_ids(pixel, batch, normal.device)
    n, t, b, wo_l = _shading_frame(normal, wo)
    u = _uniforms(seed, pix, 0, n_samples)
    s = torch.arange(n_samples, device=normal.device)
    wi_l, pdf = stratified_uniform_hemisphere(s, n_samples, u)
    wi_w = to_world(wi_l, t.unsqueeze(-2), b.unsqueeze(-2), n.unsqueeze(-2))
    alpha = ggx_alpha(roughness.detach()).unsqueeze(-1)
    fd = fixed_dirs(wo_l.unsqueeze(-2), wi_l, alpha, with_grad=roughness.requires_grad)
    fcos = eval_bsdf_fixed_dirs(fd, albedo.unsqueeze(-2), roughness.unsqueeze(-1), metallic.unsqueeze(-1))
    radiance, vis = light(wi_w)
    w = torch.where(pdf > 0, torch.full_like(pdf, TWO_PI / n_samples), torch.zeros_like(pdf))
    contrib = fcos * (radiance * (vis * w).unsqueeze(-1))
    contrib = torch.where((w > 0).unsqueeze(-1), contrib, torch.zeros_like(contrib))
    return contrib.sum(dim=-2)

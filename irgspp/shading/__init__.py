"""Monte Carlo shading core (paper §3.2-3.3): BRDF, samplers, MIS, split-sum, counter-based RNG.

Submodules: ``bsdf`` (Lambert + GGX metallic BRDF, eval/pdf/sample), ``sampling`` (cosine, GGX
VNDF, uniform/stratified hemisphere, frames), ``mis`` (balance-heuristic estimator with a light
callback, stratified baseline), ``rng`` (hash of seed, pixel, sample, dimension), ``splitsum``
(FG table from our BRDF, GGX-prefiltered env chain, irradiance), ``native`` (C++/CUDA ops).
Host/device twins live in ``csrc/include/irgspp/{rng,sampling,bsdf,env_sampling,mis}.h``.
"""

from __future__ import annotations

from .bsdf import eval_bsdf, ggx_alpha, pdf_bsdf, sample_bsdf
from .mis import env_light, mis_estimate, mis_samples, stratified_estimate

__all__ = [
    "eval_bsdf",
    "pdf_bsdf",
    "sample_bsdf",
    "ggx_alpha",
    "env_light",
    "mis_estimate",
    "mis_samples",
    "stratified_estimate",
]

"""Counter-based random numbers: a hash of (seed, pixel, sample, dimension).

Every random number is a pure function of its four keys, so the torch, C++ and CUDA paths draw
the same numbers in any order and can be compared sample by sample. The C++/CUDA twin is
``csrc/include/irgspp/rng.h``; both compute, in uint32 arithmetic (wrapping mod 2^32)::

    mix(x)     = Wellons' "lowbias32": x ^= x >> 16; x *= 0x7feb352d; x ^= x >> 15;
                 x *= 0x846ca68b; x ^= x >> 16
    step(h, k) = mix((h ^ k) + 0x9e3779b9)
    h = mix(seed + 0x9e3779b9)
    h = step(h, pixel & 0xffffffff); h = step(h, pixel >> 32)     (pixel_key)
    h = step(h, sample);             h = step(h, dim)             (uint32 output)
    u = (h >> 8) · 2^-24                                          (float32, exactly, in [0, 1))

torch has no uint32 arithmetic, so here every value is an int64 holding a uint32 and products
are split into 16-bit halves so no intermediate exceeds 2^49 (no signed overflow).

``uniform_block`` draws a whole [..., S, D] block of one seed in one pass (the seed's part of
the hash on the host, each key level once, no validation that waits for the device): the
per-iteration path of the estimators.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["hash_u32", "pixel_key", "sample_key", "uniform", "uniform_from_key", "uniform_block", "MASK32"]

MASK32 = 0xFFFFFFFF
_GOLDEN = 0x9E3779B9
_M1 = 0x7FEB352D
_M2 = 0x846CA68B
# 24 random bits are what a float32 in [0, 1) can hold exactly: (h >> 8) * 2^-24 < 1.
_U24 = 2.0**-24


def _mul32(x: Tensor, c: int) -> Tensor:
    """(x * c) mod 2^32 for x an int64 tensor in [0, 2^32) and c a uint32 constant."""
    lo = x * (c & 0xFFFF)  # < 2^48
    hi = ((x * (c >> 16)) & 0xFFFF) << 16  # only the low 16 bits of the high product survive
    return (lo + hi) & MASK32


def _mix(x: Tensor) -> Tensor:
    x = x ^ (x >> 16)
    x = _mul32(x, _M1)
    x = x ^ (x >> 15)
    x = _mul32(x, _M2)
    return x ^ (x >> 16)


def _step(h: Tensor, k: Tensor) -> Tensor:
    return _mix(((h ^ k) + _GOLDEN) & MASK32)


def _mix_int(x: int) -> int:
    """_mix on a Python int (the seed's part of the hash, computed on the host)."""
    x ^= x >> 16
    x = (x * _M1) & MASK32
    x ^= x >> 15
    x = (x * _M2) & MASK32
    return x ^ (x >> 16)


def _as_key(x, name: str, device=None) -> Tensor:
    if isinstance(x, Tensor):
        if x.is_floating_point() or x.is_complex() or x.dtype == torch.bool:
            raise TypeError(f"{name} must be an integer tensor or int, got dtype {x.dtype}")
        t = x.to(torch.int64)
    elif isinstance(x, int) and not isinstance(x, bool):
        t = torch.tensor(x, dtype=torch.int64, device=device)
    else:
        raise TypeError(f"{name} must be an int or an integer tensor, got {type(x).__name__}")
    return t


def hash_u32(seed, pixel, sample, dim) -> Tensor:
    """The uint32 hash of the keys, as int64 values in [0, 2^32); keys broadcast together.

    seed: int or integer tensor in [0, 2^32). pixel: int or int64 tensor >= 0 (< 2^63).
    sample, dim: int or integer tensor in [0, 2^32).
    """
    return _step(
        _step(sample_key(seed, pixel), _as_key(sample, "sample") & MASK32), _as_key(dim, "dim") & MASK32
    )


def pixel_key(seed, pixel) -> Tensor:
    """Per-pixel partial hash (seed, pixel) -> int64 in [0, 2^32); shape of ``pixel``."""
    p = _as_key(pixel, "pixel")
    if bool((p < 0).any()):
        raise ValueError("pixel indices must be >= 0")
    s = _as_key(seed, "seed", p.device)
    if bool(((s < 0) | (s > MASK32)).any()):
        raise ValueError(f"seed must be in [0, 2^32), got {seed}")
    h = _mix((s.to(p.device) + _GOLDEN) & MASK32)
    h = _step(h, p & MASK32)
    return _step(h, p >> 32)


def sample_key(seed, pixel, sample=None) -> Tensor:
    """(seed, pixel[, sample]) partial hash; without ``sample`` this is pixel_key."""
    h = pixel_key(seed, pixel)
    if sample is None:
        return h
    return _step(h, _as_key(sample, "sample", h.device) & MASK32)


def uniform_from_key(key: Tensor, dim) -> Tensor:
    """float32 uniforms in [0, 1) from a sample_key (int64 [...]) and dimension(s); broadcasts."""
    h = _step(key, _as_key(dim, "dim", key.device) & MASK32)
    return (h >> 8).to(torch.float32) * _U24


def uniform(seed, pixel, sample, dim) -> Tensor:
    """float32 uniform numbers in [0, 1), a pure function of the keys (broadcast together).

    Returns the broadcast shape of (pixel, sample, dim), float32 on pixel's device. Identical to
    ``irgspp::rng_uniform(seed, pixel, sample, dim)`` in C++/CUDA.
    """
    p = _as_key(pixel, "pixel")
    h = _step(sample_key(seed, p), _as_key(sample, "sample", p.device) & MASK32)
    return uniform_from_key(h, dim)


def uniform_block(seed: int, pixel: Tensor, s0: int, s1: int, dims: int) -> Tensor:
    """float32 uniforms [..., s1 - s0, dims]: entry [..., s, d] = uniform(seed, pixel, s0 + s, d).

    seed: Python int in [0, 2^32); pixel: integer tensor [...] (ids are hashed as their 64-bit
    patterns, i.e. as uint64 in C++, so negative ids are not rejected: rejecting them would wait
    for the device); s0 <= s1 and dims >= 1 ints. Bit-identical to ``uniform``; follows
    pixel's device.
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MASK32:
        raise ValueError(f"seed must be an int in [0, 2^32), got {seed!r}")
    if not (isinstance(s0, int) and isinstance(s1, int) and 0 <= s0 <= s1 <= MASK32 + 1):
        raise ValueError(f"samples: expected ints 0 <= s0 <= s1 <= 2^32, got s0={s0!r}, s1={s1!r}")
    if not (isinstance(dims, int) and dims >= 1):
        raise ValueError(f"dims must be an int >= 1, got {dims!r}")
    p = _as_key(pixel, "pixel")
    h = _step(p & MASK32, _mix_int((seed + _GOLDEN) & MASK32))  # step(h0, p) = mix((h0 ^ p) + golden)
    h = _step(h, p >> 32)
    h = _step(h.unsqueeze(-1), torch.arange(s0, s1, device=p.device, dtype=torch.int64))
    h = _step(h.unsqueeze(-1), torch.arange(dims, device=p.device, dtype=torch.int64))
    return (h >> 8).to(torch.float32) * _U24

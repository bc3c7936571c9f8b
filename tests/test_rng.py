"""Counter-based RNG: matches an independent pure-Python uint32 implementation, is uniform and
independent across dimensions/samples, and is a pure function of its keys."""

import numpy as np
import pytest
import torch
from scipy import stats

from irgspp.shading import rng

M = 0xFFFFFFFF


def _mix(x):
    x ^= x >> 16
    x = (x * 0x7FEB352D) & M
    x ^= x >> 15
    x = (x * 0x846CA68B) & M
    return x ^ (x >> 16)


def _step(h, k):
    return _mix(((h ^ k) + 0x9E3779B9) & M)


def _py_hash(seed, pixel, sample, dim):
    h = _mix((seed + 0x9E3779B9) & M)
    h = _step(h, pixel & M)
    h = _step(h, pixel >> 32)
    return _step(_step(h, sample), dim)


def test_matches_python_reference():
    g = np.random.default_rng(0)
    keys = [
        (
            int(g.integers(0, 2**32)),
            int(g.integers(0, 2**40)),
            int(g.integers(0, 2**32)),
            int(g.integers(0, 8)),
        )
        for _ in range(200)
    ]
    keys += [(0, 0, 0, 0), (M, 2**63 - 1, M, M), (1, 2**32, 0, 1)]
    for s, p, k, d in keys:
        assert int(rng.hash_u32(s, torch.tensor(p), k, d)) == _py_hash(s, p, k, d)
        u = float(rng.uniform(s, torch.tensor(p), k, d))
        assert u == (_py_hash(s, p, k, d) >> 8) * 2.0**-24


def test_range_dtype_and_broadcast():
    u = rng.uniform(7, torch.arange(1000)[:, None], torch.arange(16)[None, :], 0)
    assert u.shape == (1000, 16) and u.dtype == torch.float32
    assert float(u.min()) >= 0.0 and float(u.max()) < 1.0
    assert torch.equal(u * 2**24, torch.floor(u * 2**24))  # 24-bit grid, exact
    # Pure function of the keys: recomputing one entry alone gives the same value.
    assert float(u[123, 5]) == float(rng.uniform(7, torch.tensor(123), 5, 0))


def test_uniformity_and_independence():
    pix = torch.arange(20000)[:, None]
    s = torch.arange(8)[None, :]
    u0 = rng.uniform(3, pix, s, 0).flatten().numpy()
    u1 = rng.uniform(3, pix, s, 1).flatten().numpy()
    # 1D: 64 bins, 160k numbers.
    c = np.histogram(u0, bins=64, range=(0, 1))[0]
    assert stats.chisquare(c).pvalue > 1e-4
    # 2D (dims 0 and 1 jointly): 16x16 bins.
    c2 = np.histogram2d(u0, u1, bins=16, range=[[0, 1], [0, 1]])[0].ravel()
    assert stats.chisquare(c2).pvalue > 1e-4
    # Consecutive samples of one pixel, and neighbouring pixels, are uncorrelated.
    a = rng.uniform(3, pix, s, 0).numpy()
    assert abs(np.corrcoef(a[:, 0], a[:, 1])[0, 1]) < 0.03
    assert abs(np.corrcoef(a[:-1, 0], a[1:, 0])[0, 1]) < 0.03
    # Another seed gives another stream.
    assert not np.array_equal(a, rng.uniform(4, pix, s, 0).numpy())


def test_bad_keys():
    with pytest.raises(ValueError, match="seed"):
        rng.uniform(-1, torch.arange(3), 0, 0)
    with pytest.raises(ValueError, match="pixel"):
        rng.uniform(0, torch.tensor([-1]), 0, 0)
    with pytest.raises(TypeError, match="pixel"):
        rng.uniform(0, torch.zeros(3), 0, 0)


def test_uniform_block_is_the_same_stream():
    g = np.random.default_rng(1)
    pix = torch.tensor([0, 1, 7, 2**32 - 1, 2**32 + 5, 2**40 + 3, 2**63 - 1, int(g.integers(0, 2**62))])
    for seed in (0, 1, 12345, M):
        got = rng.uniform_block(seed, pix, 3, 11, 2)
        ref = rng.uniform(seed, pix[:, None, None], torch.arange(3, 11)[None, :, None], torch.arange(2))
        assert got.shape == (8, 8, 2) and torch.equal(got, ref)
    # Negative ids hash as their 64-bit patterns (uint64 in C++), not rejected: no device sync.
    neg = rng.uniform_block(9, torch.tensor([-1, -(2**40)]), 0, 2, 1)
    for k, p in enumerate((2**64 - 1, 2**64 - 2**40)):
        for s in range(2):
            assert float(neg[k, s, 0]) == (_py_hash(9, p, s, 0) >> 8) * 2.0**-24
    with pytest.raises(ValueError, match="seed"):
        rng.uniform_block(2**32, pix, 0, 1, 1)
    with pytest.raises(ValueError, match="samples"):
        rng.uniform_block(0, pix, 3, 2, 1)

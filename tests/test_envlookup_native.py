"""EnvMap.lookup(backend="native") (csrc/envlookup) against the torch lookup: values and the
gradient w.r.t. the map, at poles, the zero vector, the u seam and texel centres; errors; CUDA."""

import pytest
import torch

from irgspp import native_info
from irgspp.envmap import EnvMap

needs_native = pytest.mark.skipif(
    "env_lookup" not in native_info()["ops"], reason="irgspp._C without env_lookup"
)


def _dirs(n: int, seed: int, env: EnvMap) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g) * torch.rand(n, 1, generator=g) * 3  # not unit
    d[:6] = torch.tensor([[0.0, 0, 1], [0, 0, -1], [0, 0, 0], [-1.0, 0, 0], [-1.0, -0.0, 0.3], [1e-20, 0, 1]])
    td = env.texel_directions().reshape(-1, 3)[:32]  # texel centres
    d[6 : 6 + len(td)] = td
    return d


def _run(env_data, dirs, backend, w):
    data = env_data.clone().requires_grad_()
    out = EnvMap(data).lookup(dirs, backend=backend)
    (g,) = torch.autograd.grad((out * w).sum(), data)
    return out.detach(), g


@needs_native
@pytest.mark.parametrize("hw", [(16, 32), (7, 5)])
def test_native_lookup_matches_reference(hw):
    h, w = hw
    data = torch.exp(torch.randn(h, w, 3, generator=torch.Generator().manual_seed(1)))
    env = EnvMap(data)
    dirs = _dirs(5000, 2, env).reshape(50, 100, 3)  # batch dims kept
    wt = torch.randn(50, 100, 3, generator=torch.Generator().manual_seed(3))
    v_ref, g_ref = _run(data, dirs, "reference", wt)
    v_nat, g_nat = _run(data, dirs, "native", wt)
    assert v_nat.shape == (50, 100, 3)
    # atan2f vs torch's atan2 differ by an ulp: u moves by ~1e-7, the value by ~1e-7 x W x texel step.
    torch.testing.assert_close(v_nat, v_ref, rtol=1e-4, atol=1e-6 * float(v_ref.abs().max()))
    torch.testing.assert_close(g_nat, g_ref, rtol=1e-4, atol=1e-5 * float(g_ref.abs().max()))


@needs_native
def test_native_lookup_nonfinite_directions():
    # A NaN direction gives a NaN row (as the torch lookup does) through a valid texel index, not an
    # undefined float-to-integer cast; an infinite one is a direction like any other; finite rows
    # beside them are untouched.
    data = torch.exp(torch.randn(8, 16, 3, generator=torch.Generator().manual_seed(4)))
    env = EnvMap(data)
    nan = float("nan")
    inf = float("inf")
    dirs = torch.tensor([[nan, 0.0, 1.0], [0.3, -0.2, 0.9], [1.0, nan, 0.0], [nan, nan, nan], [inf, 0, 0]])
    ref = env.lookup(dirs)
    nat = env.lookup(dirs, backend="native")
    assert torch.equal(torch.isnan(nat), torch.isnan(ref))
    assert torch.isnan(nat[[0, 2, 3]]).all()
    fin = ~torch.isnan(ref)
    torch.testing.assert_close(nat[fin], ref[fin], rtol=1e-5, atol=1e-6)


@needs_native
def test_native_lookup_errors():
    env = EnvMap(torch.rand(8, 16, 3))
    with pytest.raises(ValueError, match="no gradient w.r.t. dirs"):
        env.lookup(torch.randn(4, 3, requires_grad=True), backend="native")
    with pytest.raises(TypeError, match="float32"):
        EnvMap(torch.rand(8, 16, 3, dtype=torch.float64)).lookup(torch.randn(4, 3), backend="native")
    with pytest.raises(ValueError, match="backend"):
        env.lookup(torch.randn(4, 3), backend="fast")


@pytest.mark.cuda
@needs_native
def test_native_lookup_cuda_matches_cpu():
    if not native_info()["cuda"]:
        pytest.skip("built without CUDA kernels")
    data = torch.exp(torch.randn(32, 64, 3, generator=torch.Generator().manual_seed(4)))
    dirs = _dirs(100000, 5, EnvMap(data))
    wt = torch.randn(100000, 3, generator=torch.Generator().manual_seed(6))
    v_cpu, g_cpu = _run(data, dirs, "native", wt)
    v_gpu, g_gpu = _run(data.cuda(), dirs.cuda(), "native", wt.cuda())
    # nvcc contracts x = u*W - 0.5 into one FMA (the host build has -ffp-contract=off) and CUDA's
    # atan2f is within 2 ulp: the texel coordinate differs by a few ulp of W, i.e. every bilinear
    # weight by at most DX (measured on an H100: 0.5% of the values beyond 1e-5 relative, the largest
    # 1.5e-4 = 3e-6 x the largest texel step). Values: within DX x the largest step between adjacent
    # texels; gradients: within DX x the |weight| mass each texel receives (its gradient for |wt|)
    # x 4 (a tap weight can move from 0 to DX) plus 1e-6 of the largest.
    dx = 8.0 * data.shape[1] * 2.0**-24
    step = max(float(data.diff(dim=0).abs().max()), float(data.diff(dim=1).abs().max()))
    dv = (v_gpu.cpu() - v_cpu).abs()
    assert float(dv.max()) <= dx * step, (float(dv.max()), dx * step)
    assert float((dv <= 1e-6 + 1e-5 * v_cpu.abs()).float().mean()) > 0.99
    _, g_mass = _run(data, dirs, "native", wt.abs())
    dg = (g_gpu.cpu() - g_cpu).abs()
    assert bool((dg <= 4 * dx * g_mass + 1e-6 * float(g_cpu.abs().max())).all()), float(dg.max())

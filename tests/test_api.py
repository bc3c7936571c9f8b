"""Top-level entry points of ``import irgspp``."""

import pytest
import torch

import irgspp


def test_entry_points_resolve_to_their_submodules():
    from irgspp.camera import Camera
    from irgspp.envmap import EnvMap
    from irgspp.gaussians import Gaussians2D
    from irgspp.raster import rasterize
    from irgspp.render import relight
    from irgspp.tracing import MeshTracer
    from irgspp.tracing.gaussian import GaussianTracer

    assert irgspp.rasterize is rasterize
    assert irgspp.relight is relight
    assert irgspp.MeshTracer is MeshTracer
    assert irgspp.GaussianTracer is GaussianTracer
    assert irgspp.EnvMap is EnvMap and irgspp.Camera is Camera and irgspp.Gaussians2D is Gaussians2D
    for name in irgspp.__all__:
        assert getattr(irgspp, name) is not None, name


def test_denoise_module_is_callable():
    from irgspp.denoise import denoise, denoise_layers  # the module keeps its functions

    g = torch.Generator().manual_seed(0)
    depth = 1.0 + torch.rand(1, 12, 10, generator=g)
    normal = torch.nn.functional.normalize(torch.rand(1, 12, 10, 3, generator=g) - 0.5, dim=-1)
    color = torch.rand(1, 12, 10, 3, generator=g)
    assert callable(denoise_layers)
    expected = denoise(color, depth, normal)
    torch.testing.assert_close(irgspp.denoise(color, depth, normal), expected, rtol=0, atol=0)
    with pytest.raises(ValueError):
        irgspp.denoise(color[0, 0], depth, normal)


def test_unknown_attribute_raises():
    with pytest.raises(AttributeError, match="no attribute"):
        irgspp.not_a_thing  # noqa: B018

"""The native build: loading, what it reports, the smoke op on CPU and CUDA vs its torch twin."""

import glob
import os
import re
import subprocess
import sys
from collections import Counter

import pytest
import torch

import irgspp
from irgspp import constants
from irgspp.numerics import safe_normalize

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _smoke_input(seed: int, r: int = 4096) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(r, 3, generator=g) * torch.logspace(-12, 6, r).unsqueeze(1)
    v[:5] = 0.0  # degenerate vectors take the +z fallback
    v[5] = torch.tensor([1e-11, 0.0, 0.0])  # |v|^2 = 1e-22 < NORMALIZE_EPS2
    return v


def test_import_is_cheap_and_reports():
    info = irgspp.native_info()
    assert set(["built", "cuda", "cuda_available", "ops", "error"]) <= set(info)
    assert info["built"], f"extension not built: {info['error']}"
    assert "smoke_normalize" in info["ops"]


def test_import_without_extension_does_not_fail(tmp_path):
    # A copy of the pure-Python package without _C*.so: import works, native_info says why.
    import shutil

    dst = tmp_path / "irgspp"
    shutil.copytree(os.path.join(ROOT, "irgspp"), dst, ignore=shutil.ignore_patterns("_C*.so", "__pycache__"))
    code = (
        # An editable install's finder would map irgspp._C back to the repository: drop it.
        "import sys; sys.meta_path = [f for f in sys.meta_path if 'editable' not in repr(f).lower()];"
        "import irgspp, torch; i = irgspp.native_info(); assert not i['built'] and i['error'];"
        "from irgspp._native import smoke_normalize\n"
        "try:\n smoke_normalize(torch.zeros(2,3))\n"
        "except RuntimeError as e:\n assert 'build' in str(e); print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "ok" in out.stdout


def test_source_stems_unique():
    files = glob.glob(os.path.join(ROOT, "csrc", "**", "*.cpp"), recursive=True)
    files += glob.glob(os.path.join(ROOT, "csrc", "**", "*.cu"), recursive=True)
    stems = Counter(os.path.splitext(os.path.basename(f))[0] for f in files)
    assert files and all(n == 1 for n in stems.values()), [s for s, n in stems.items() if n > 1]


def test_cu_files_include_no_torch():
    for f in glob.glob(os.path.join(ROOT, "csrc", "**", "*.cu*"), recursive=True):
        text = open(f).read()
        assert not re.search(r"#include\s*[<\"](torch|ATen|c10)/", text), f


def test_compiled_constants_match_python():
    compiled = irgspp.native_info()["constants"]
    assert compiled
    for name, value in compiled.items():
        # float32 in C++: agreement to float32 rounding.
        assert value == pytest.approx(getattr(constants, name), rel=1e-6), name


def test_raster_tile_of_the_build():
    tile = irgspp.native_info()["raster_tile"]
    assert tile in (8, 16, 32)
    from irgspp.raster import TILE_SIZE

    assert TILE_SIZE == tile


def test_header_constants_match_python():
    text = open(os.path.join(ROOT, "csrc", "include", "irgspp", "constants.h")).read()
    found = dict(re.findall(r"constexpr float (\w+) = ([^;]+);", text))
    py = {k: v for k, v in vars(constants).items() if k.isupper()}
    assert set(found) == set(py), set(found) ^ set(py)
    for name, expr in found.items():
        value = eval(expr.replace("f", ""), {})  # noqa: S307 - literal arithmetic from our own header
        assert value == pytest.approx(py[name], rel=1e-7), name


@pytest.mark.parametrize("seed", [0, 1])
def test_smoke_cpu_matches_torch(seed):
    from irgspp._native import smoke_normalize

    v = _smoke_input(seed)
    out = smoke_normalize(v)
    ref = safe_normalize(v.double()).float()
    # One rsqrt-vs-sqrt+divide rounding difference: a few float32 ulps.
    torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-7)
    assert torch.equal(out[:5], torch.tensor([[0.0, 0.0, 1.0]]).expand(5, 3))


@pytest.mark.cuda
@pytest.mark.parametrize("seed", [0, 1])
def test_smoke_cuda_matches_cpu(seed):
    from irgspp._native import smoke_normalize

    assert irgspp.native_info()["cuda"], "CUDA kernels were not built"
    v = _smoke_input(seed)
    out = smoke_normalize(v.cuda()).cpu()
    torch.testing.assert_close(out, smoke_normalize(v), rtol=1e-6, atol=1e-7)


def test_bad_input_errors():
    from irgspp._native import smoke_normalize

    with pytest.raises(ValueError, match=r"\[R,3\]"):
        smoke_normalize(torch.zeros(4, 2))
    with pytest.raises(TypeError, match="float32"):
        smoke_normalize(torch.zeros(4, 3, dtype=torch.float64))

"""Build of irgspp's native extension ``irgspp._C``.

C++ CPU kernels are always built. CUDA kernels are built when ``IRGSPP_CUDA`` allows it:
  IRGSPP_CUDA=auto (default)  CUDA when torch is a CUDA build and nvcc is found
  IRGSPP_CUDA=1               CUDA required (error if impossible)
  IRGSPP_CUDA=0               CPU only
Whether a GPU is visible never matters. CUDA architectures come from TORCH_CUDA_ARCH_LIST
(default "9.0", Hopper). Install with ``pip install -e . --no-build-isolation`` so the build uses
the torch already installed (an isolated build would download another torch).
"""

from __future__ import annotations

import glob
import os
import sys
from collections import Counter

from setuptools import setup

ROOT = os.path.dirname(os.path.abspath(__file__))
CSRC = os.path.join(ROOT, "csrc")

try:
    import torch
    from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension
except ImportError:  # pragma: no cover - only on a machine without torch
    sys.exit(
        "irgspp: torch must be installed before building (pip install torch), and the build must "
        "run without isolation: pip install -e . --no-build-isolation"
    )


def _sources() -> tuple[list[str], list[str]]:
    cpp = sorted(glob.glob(os.path.join(CSRC, "**", "*.cpp"), recursive=True))
    cu = sorted(glob.glob(os.path.join(CSRC, "**", "*.cu"), recursive=True))
    # Object files are named after the source stem: two files with one stem would overwrite
    # each other's objects in some build backends, so stems must be unique across csrc/.
    stems = Counter(os.path.splitext(os.path.basename(p))[0] for p in cpp + cu)
    dup = sorted(s for s, n in stems.items() if n > 1)
    if dup:
        sys.exit(f"irgspp: source file stems must be unique across csrc/, duplicated: {dup}")
    rel = lambda ps: [os.path.relpath(p, ROOT) for p in ps]  # noqa: E731
    return rel(cpp), rel(cu)


def _want_cuda() -> bool:
    mode = os.environ.get("IRGSPP_CUDA", "auto").strip().lower()
    if mode not in ("auto", "0", "1"):
        sys.exit(f"irgspp: IRGSPP_CUDA must be auto, 0 or 1, got {mode!r}")
    if mode == "0":
        return False
    nvcc = CUDA_HOME is not None and os.path.exists(os.path.join(CUDA_HOME, "bin", "nvcc"))
    possible = torch.version.cuda is not None and nvcc
    if mode == "1" and not possible:
        sys.exit(
            "irgspp: IRGSPP_CUDA=1 but CUDA kernels cannot be built: "
            f"torch.version.cuda={torch.version.cuda!r}, CUDA_HOME={CUDA_HOME!r} (nvcc needed)"
        )
    return possible


def _extension():
    cpp, cu = _sources()
    with_cuda = _want_cuda()
    include = [os.path.join(CSRC, "include")]
    # No FMA contraction on the host: the CPU paths are compared bit for bit with CUDA kernels that
    # use explicitly rounded operations.
    cxx = ["-O3", "-std=c++20", "-fopenmp", "-ffp-contract=off"]
    link = ["-fopenmp"]
    # Raster tile edge (8, 16 or 32 pixels; default 8, raster_math.h says why): a build-time
    # choice, for A/B measurements.
    tile = os.environ.get("IRGSPP_RASTER_TILE", "8").strip()
    if tile not in ("8", "16", "32"):
        sys.exit(f"irgspp: IRGSPP_RASTER_TILE must be 8, 16 or 32, got {tile!r}")
    tile_def = [("IRGSPP_RASTER_TILE", tile)]
    if with_cuda:
        archs = os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "9.0")
        defines = [("IRGSPP_WITH_CUDA", "1"), ("IRGSPP_CUDA_ARCHS", f'"{archs}"')] + tile_def
        nvcc = ["-O3", "-std=c++17", "--expt-relaxed-constexpr", "-lineinfo"]
        return CUDAExtension(
            "irgspp._C",
            cpp + cu,
            include_dirs=include,
            define_macros=defines,
            extra_compile_args={"cxx": cxx, "nvcc": nvcc},
            extra_link_args=link,
        )
    return CppExtension(
        "irgspp._C",
        cpp,
        include_dirs=include,
        define_macros=tile_def,
        extra_compile_args={"cxx": cxx},
        extra_link_args=link,
    )


setup(
    ext_modules=[_extension()],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
)

"""The gsplat-semantics emulation of benchmarks/gsplat_semantics.py (used to attribute the
rasterizer's residual against gsplat to named causes) must itself be right: in float64, its
"ours" and "gsplat" modes reproduce the float64 torch reference rasterizer on a small scene where
no definitional difference applies, and our native float32 render is within float32 noise of both.
"""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

gs = pytest.importorskip("gsplat_semantics")


def test_emulation_matches_reference_fp64():
    r = gs.analyse(3000, 80, 64, probe=False, small_reference=True)
    ref = r["reference64"]
    # float64 emulations vs the float64 reference: the same definition, summation order only
    assert ref["ref|ours64"]["max"] < 1e-6
    assert ref["ref|gs64"]["max"] < 1e-6
    # our float32 native render vs the float64 reference: float32 noise, far below 1e-4 here
    assert ref["ref|native"]["max"] < 3e-5
    # the tile-list switch (gsplat's 3.33-sigma boxes vs our rectangles) changes no interior pixel
    assert r["diff"]["gs64|gs64_ourlists"]["max"] == 0.0
    # every pixel compared (the tile interior of 80 x 64: 5 x 4 tiles x 10 x 10)
    assert ref["ref|native"]["n"] == 2000


def test_explained_rules():
    base = {"cut_rel": 1.0, "term_rel": 1.0, "graze_w": 0.0}
    assert not gs.explained(base)
    assert gs.explained(dict(base, cut_rel=5e-4))
    assert gs.explained(dict(base, term_rel=5e-4))
    assert gs.explained(dict(base, graze_w=0.05))
    assert not gs.explained(dict(base, cut_rel=2e-3, term_rel=2e-3, graze_w=0.01))

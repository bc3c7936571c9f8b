"""Stage 1's loss head (irgspp.train.stage1.loss_head): the terms after the rasterizer as one
function of tensors, and its CUDA-graph capture (stage1.graph_loss)."""

from __future__ import annotations

import os

import pytest
import torch

from irgspp import native_info
from irgspp.raster import depth_to_normal
from irgspp.train.common import load_train_data, render_gbuffer
from irgspp.train.config import DataConfig, Stage1Config
from irgspp.train.stage1 import LossFlags, Stage1Trainer, loss_head, loss_head_inputs

pytestmark = pytest.mark.skipif(not native_info()["built"], reason="irgspp._C not built")

TINY = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "scenes", "tiny")
# Every term on from the first iteration.
ALL_ON = {"pbr_from": 0, "normal_from": 0, "dist_from": 0, "lambda_light": 0.01}
ALL_ON |= {"lambda_smooth_albedo": 0.25, "lambda_dist": 0.1}


def _cfg(**kw):
    base = dict(iterations=10, init_points=300, sh_degree=1, env_height=8, env_width=16, **ALL_ON)
    base.update(kw)
    return Stage1Config(**base)


def _head_inputs(tr: Stage1Trainer, flags: LossFlags, i: int = 1):
    cam = tr.data.train_cams[i]
    gb = render_gbuffer(tr.g, cam, tr.data.background, sh_degree=1)
    dn = depth_to_normal(gb.out.depth, cam) if flags.normal else None
    return loss_head_inputs(flags, gb, dn, tr.env.raw, tr.data, i, tr.env_anchor)


@pytest.mark.parametrize("pbr", [False, True])
def test_loss_head_terms_follow_the_flags_cpu(pbr):
    """The step's loss terms are loss_head's, named by LossFlags.terms in its order, and each term
    switched off drops out (the others unchanged)."""
    data = load_train_data(DataConfig(path=TINY, resolution=4), torch.device("cpu"))
    cfg = _cfg(pbr_from=0 if pbr else 100)
    tr = Stage1Trainer(cfg, data, seed=0)
    out = tr.step()
    names = [k for k in out if k not in ("loss", "splats")]
    expect = (
        ["rgb", "pbr", "mask", "normal", "light", "smooth_albedo", "dist"]
        if pbr
        else ["rgb", "mask", "normal", "dist"]
    )
    assert names == expect == LossFlags(pbr, True, True, pbr, pbr, True).terms()
    assert abs(float(out["loss"]) - sum(float(out[k]) for k in names)) < 1e-5
    flags = LossFlags(pbr=True, mask=True, normal=True, light=True, smooth_albedo=True, dist=True)
    inputs = _head_inputs(tr, flags)
    full = loss_head(cfg, data.background, flags, *inputs)
    assert full.shape == (len(flags.terms()),) and torch.isfinite(full).all()
    no_normal = LossFlags(pbr=True, mask=True, normal=False, light=True, smooth_albedo=True, dist=True)
    part = loss_head(cfg, data.background, no_normal, *_head_inputs(tr, no_normal))
    keep = [j for j, n in enumerate(flags.terms()) if n != "normal"]
    assert torch.allclose(part, full[keep], rtol=1e-6, atol=0)


def test_env_scale_term_and_its_anchor_through_a_checkpoint_cpu():
    """stage1.lambda_env_scale > 0: the step's terms gain "env_scale" after "light" (zero at the
    first PBR iteration: the env is still the constant start, the anchor), and the anchor is kept
    in the checkpoint state, so a resumed run pins the same level."""
    data = load_train_data(DataConfig(path=TINY, resolution=4), torch.device("cpu"))
    cfg = _cfg(lambda_env_scale=1.0)
    tr = Stage1Trainer(cfg, data, seed=0)
    out = tr.step()
    names = [k for k in out if k not in ("loss", "splats")]
    assert names == ["rgb", "pbr", "mask", "normal", "light", "env_scale", "smooth_albedo", "dist"]
    assert float(out["env_scale"]) < 1e-10
    for _ in range(3):
        out = tr.step()
    assert float(out["env_scale"]) > 0  # the env moved off its start
    anchor = tr.env_anchor.clone()
    ck = {"iteration": tr.iteration, **tr.state_dict()}
    assert torch.equal(ck["state"]["env.anchor"], anchor)
    again = Stage1Trainer(cfg, data, seed=0, checkpoint=ck)
    assert torch.equal(again.env_anchor, anchor)
    del ck["state"]["env.anchor"]  # an older checkpoint: the loaded env's own level
    older = Stage1Trainer(cfg, data, seed=0, checkpoint=ck)
    flags = LossFlags(
        pbr=True, mask=False, normal=False, light=False, smooth_albedo=False, dist=False, env_scale=True
    )
    inputs = loss_head_inputs(
        flags,
        render_gbuffer(older.g, data.train_cams[0], data.background),
        None,
        older.env.raw,
        data,
        0,
        older.env_anchor,
    )
    assert loss_head(cfg, data.background, flags, *inputs)[-1].item() < 1e-10
    with pytest.raises(ValueError, match="lambda_env_scale"):
        _cfg(lambda_env_scale=-1.0)


@pytest.mark.cuda
def test_graphed_loss_head_matches_eager_cuda():
    """stage1.graph_loss: the captured head gives the eager head's terms and input gradients for
    several views (new inputs copied into the graph each call), every term on (the env-scale
    anchor among the inputs), and a short training run with it ends where the eager run does up to
    float-level drift."""
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA GPU")
    data = load_train_data(DataConfig(path=TINY, resolution=2), torch.device("cuda"))
    cfg = _cfg(graph_loss=True, lambda_env_scale=1.0)
    tr = Stage1Trainer(cfg, data, seed=0)
    with torch.no_grad():  # off the anchor, so that the env-scale term and its gradient are not 0
        tr.env.raw.add_(0.1 * torch.randn_like(tr.env.raw))
    flags = LossFlags(
        pbr=True, mask=True, normal=True, light=True, smooth_albedo=True, dist=True, env_scale=True
    )
    for i in (0, 3, 5):
        ins = _head_inputs(tr, flags, i)
        head = tr._graphed_head(flags, ins)
        res = []
        for f in (head, lambda *a: loss_head(cfg, data.background, flags, *a)):
            leaves = [None if t is None else t.detach().clone().requires_grad_(t.requires_grad) for t in ins]
            vals = f(*leaves)
            (vals * torch.arange(1, vals.numel() + 1, device="cuda")).sum().backward()
            res.append(
                (vals.detach(), [None if t is None or not t.requires_grad else t.grad for t in leaves])
            )
        (va, ga), (vb, gb) = res
        torch.testing.assert_close(va, vb, rtol=1e-5, atol=1e-7)
        for x, y in zip(ga, gb, strict=True):
            if y is not None:
                torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-6 * float(y.abs().max()) + 1e-12)
    assert len(tr._graphs) == 1  # one capture serves every view
    losses = {}
    for graph in (True, False):
        t = Stage1Trainer(_cfg(graph_loss=graph, iterations=30, lambda_env_scale=1.0), data, seed=0)
        losses[graph] = [float(t.step()["loss"]) for _ in range(30)]
    a, b = torch.tensor(losses[True]), torch.tensor(losses[False])
    assert torch.allclose(a[:5], b[:5], rtol=1e-4) and torch.allclose(a, b, rtol=5e-2)


def test_graph_plumbing_with_a_stand_in_capture_cpu(monkeypatch):
    """The graph path's plumbing on a CPU: make_graphed_callables replaced by a stand-in that
    records the sample arguments and returns the callable itself. One capture per set of active
    terms (not per view or splat count), only the present inputs passed, with their requires_grad,
    and the same terms and gradients as the eager step."""
    data = load_train_data(DataConfig(path=TINY, resolution=4), torch.device("cpu"))
    captured = []

    def stand_in(fn, sample, allow_unused_input=False):
        captured.append([(tuple(t.shape), t.requires_grad) for t in sample])
        return fn

    monkeypatch.setattr(torch.cuda, "make_graphed_callables", stand_in)
    runs = {}
    for graph in (False, True):
        torch.manual_seed(0)
        cfg = _cfg(graph_loss=graph, pbr_from=3, densify_from=2, densify_every=2, lambda_env_scale=1.0)
        tr = Stage1Trainer(cfg, data, seed=0)
        if graph:
            monkeypatch.setattr(tr, "_use_graphs", lambda: True)
        runs[graph] = [tr.step() for _ in range(6)]
        if graph:
            assert len(tr._graphs) == 2 == len(captured)  # before and after pbr_from
            assert tr.g.num != 300  # densified meanwhile, no new capture
    assert captured[0][0] == (tuple(data.train_rgb[0].shape), True)  # rgb first, needing grad
    assert len(captured[1]) > len(captured[0])  # the PBR inputs join
    assert captured[1][-1] == ((3,), False)  # the env-scale anchor last, a constant
    for a, b in zip(runs[False], runs[True], strict=True):
        assert list(a) == list(b)
        for k in a:
            if k != "splats":
                torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-7)

"""scripts/ab_pick.py: which opt-in speed options won their GPU A/B (synthetic result files)."""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts"))

import ab_pick  # noqa: E402


def _write(path, doc):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(doc, f)


def _results(tmp_path, graph_ms, grid_ms, pers_ms, tests="0"):
    res = tmp_path / "results"
    _write(str(res / "profile_800_300k" / "profile_train.json"), {"stage1": {"wall_ms_per_iter": 12.0}})
    _write(
        str(res / "profile_800_300k_graph" / "profile_train.json"), {"stage1": {"wall_ms_per_iter": graph_ms}}
    )
    steps = [
        {
            "trace_k": 16,
            "trace_t_min": 0.01,
            "trace_build": "sah_split",
            "trace_schedule": "grid",
            "step_ms": grid_ms,
        },
        {
            "trace_k": 16,
            "trace_t_min": 0.01,
            "trace_build": "sah_split",
            "trace_schedule": "persistent",
            "step_ms": pers_ms,
        },
    ]
    _write(str(res / "stage2_trace_cost_cuda.json"), {"step_times": {"trained": steps}})
    (tmp_path / "ab.log").write_text(f"== tests (limit 150 s)\n== tests: exit {tests}\n")
    return str(res)


def test_picks_the_options_that_won(tmp_path, capsys):
    assert ab_pick.main([_results(tmp_path, 8.0, 36.0, 30.0)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "stage1.graph_loss=true,stage2.trace_schedule=persistent"
    assert "12.00 ms (eager) vs 8.00 ms (graphs)" in out.err


def test_within_the_margin_or_slower_is_not_picked(tmp_path, capsys):
    assert ab_pick.main([_results(tmp_path, 11.8, 36.0, 36.5)]) == 0
    assert capsys.readouterr().out.strip() == ""


def test_failed_tests_pick_nothing(tmp_path, capsys):
    assert ab_pick.main([_results(tmp_path, 8.0, 36.0, 30.0, tests="1")]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "" and "tests step failed" in out.err


def test_bench_rows_stand_in_for_a_missing_stage2cost(tmp_path, capsys):
    res = tmp_path / "results"
    rows = [
        {"n": 300000, "rays": "sec_incoherent_sah", "mrays_s": 77.9},
        {"n": 300000, "rays": "sec_incoherent_sah_persist", "mrays_s": 95.0},
    ]
    _write(str(res / "bench_gstrace.json"), {"results": rows})
    assert ab_pick.main([str(res)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "stage2.trace_schedule=persistent" and "no profile800" in out.err


def test_pixels_order_is_picked_only_where_it_beats_the_default_coherent(tmp_path, capsys):
    res = _results(tmp_path, 12.0, 36.0, 30.0)
    doc = json.load(open(os.path.join(res, "stage2_trace_cost_cuda.json")))
    base = {"trace_k": 16, "trace_t_min": 0.01, "trace_build": "sah_split"}
    doc["step_times"]["trained"] += [
        {**base, "trace_schedule": "grid", "trace_order": "coherent", "step_ms": 40.0},
        {**base, "trace_schedule": "persistent", "trace_order": "coherent", "step_ms": 30.5},
    ]
    _write(os.path.join(res, "stage2_trace_cost_cuda.json"), doc)
    assert ab_pick.main([res]) == 0
    out = capsys.readouterr()
    # The persistent launch won in the pixels' order (30 vs 36 ms); under it the pixels' order is
    # within the margin of the coherent one (30 vs 30.5): the default stays, whatever the grid's.
    assert out.out.strip() == "stage2.trace_schedule=persistent"
    assert "30.0 ms (pixels) vs 30.5 ms (coherent), persistent launch" in out.err
    doc["step_times"]["trained"][-1]["step_ms"] = 35.0
    _write(os.path.join(res, "stage2_trace_cost_cuda.json"), doc)
    assert ab_pick.main([res]) == 0
    assert capsys.readouterr().out.strip() == "stage2.trace_schedule=persistent,stage2.trace_order=pixels"


def test_sync_free_binning_is_picked_from_the_trained_model_profiles(tmp_path, capsys):
    res = tmp_path / "results"
    _write(
        str(res / "profile_s2trained_split" / "profile_train.json"), {"stage2": {"wall_ms_per_iter": 50.1}}
    )
    _write(
        str(res / "profile_s2trained_capbin" / "profile_train.json"), {"stage2": {"wall_ms_per_iter": 46.0}}
    )
    assert ab_pick.main([str(res)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "stage2.sync_free_binning=true"
    assert "50.10 ms (exact lists) vs 46.00 ms (capacity)" in out.err
    # Within the margin: not picked; without the pair: said so.
    _write(
        str(res / "profile_s2trained_capbin" / "profile_train.json"), {"stage2": {"wall_ms_per_iter": 49.5}}
    )
    assert ab_pick.main([str(res)]) == 0
    assert capsys.readouterr().out.strip() == ""
    os.remove(str(res / "profile_s2trained_split" / "profile_train.json"))
    assert ab_pick.main([str(res)]) == 0
    assert "no profile_s2trained split / capbin pair" in capsys.readouterr().err

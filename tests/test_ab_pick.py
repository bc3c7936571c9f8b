"""scripts/ab_pick.py: which speed options won their GPU A/B (synthetic result files), printed
only where the winner is not the config's value already."""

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


def _config(tmp_path, graph="false", schedule="grid", capbin="false", order="coherent"):
    """A config whose values of the four options are given (the rest: the built-in defaults)."""
    p = tmp_path / "cfg.yaml"
    p.write_text(
        f"stage1:\n  graph_loss: {graph}\nstage2:\n  trace_schedule: {schedule}\n"
        f"  sync_free_binning: {capbin}\n  trace_order: {order}\n"
    )
    return ["--config", str(p)]


def _step(schedule, ms, order="pixels"):
    return {
        "trace_k": 16,
        "trace_t_min": 0.01,
        "trace_build": "sah_split",
        "trace_schedule": schedule,
        "trace_order": order,
        "step_ms": ms,
    }


def _results(tmp_path, graph_ms, grid_ms, pers_ms, tests="0"):
    res = tmp_path / "results"
    _write(str(res / "profile_s1trained" / "profile_train.json"), {"stage1": {"wall_ms_per_iter": 12.0}})
    graph = {"stage1": {"wall_ms_per_iter": graph_ms}}
    _write(str(res / "profile_s1trained_graph" / "profile_train.json"), graph)
    steps = [_step("grid", grid_ms), _step("persistent", pers_ms)]
    _write(str(res / "stage2_trace_cost_cuda.json"), {"step_times": {"trained": steps}})
    (tmp_path / "ab.log").write_text(f"== tests (limit 150 s)\n== tests: exit {tests}\n")
    return str(res)


def _cost(res):
    return json.load(open(os.path.join(res, "stage2_trace_cost_cuda.json")))


def _save_cost(res, doc):
    _write(os.path.join(res, "stage2_trace_cost_cuda.json"), doc)


def test_picks_the_options_that_won(tmp_path, capsys):
    assert ab_pick.main([_results(tmp_path, 8.0, 36.0, 30.0), *_config(tmp_path)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "stage1.graph_loss=true,stage2.trace_schedule=persistent"
    assert "12.00 ms (false) vs 8.00 ms (true): true won" in out.err


def test_a_winner_that_is_the_config_value_is_not_printed(tmp_path, capsys):
    res = _results(tmp_path, 8.0, 36.0, 30.0)
    assert ab_pick.main([res, *_config(tmp_path, graph="true", schedule="persistent")]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == ""
    assert "true won, already the config's" in out.err
    # The other way round: the config says persistent, grid wins: grid is printed.
    res = _results(tmp_path, 8.0, 30.0, 36.0)
    assert ab_pick.main([res, *_config(tmp_path, graph="true", schedule="persistent")]) == 0
    assert capsys.readouterr().out.strip() == "stage2.trace_schedule=grid"


def test_within_the_margin_or_slower_is_not_picked(tmp_path, capsys):
    assert ab_pick.main([_results(tmp_path, 11.8, 36.0, 36.5), *_config(tmp_path)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == ""
    assert "within 3%, stays grid" in out.err


def test_failed_tests_pick_nothing(tmp_path, capsys):
    assert ab_pick.main([_results(tmp_path, 8.0, 36.0, 30.0, tests="1"), *_config(tmp_path)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "" and "tests step failed" in out.err


def test_bench_rows_stand_in_for_a_missing_stage2cost(tmp_path, capsys):
    res = tmp_path / "results"
    rows = [
        {"n": 300000, "rays": "sec_incoherent_sah", "mrays_s": 77.9},
        {"n": 300000, "rays": "sec_incoherent_sah_persist", "mrays_s": 95.0},
    ]
    _write(str(res / "bench_gstrace.json"), {"results": rows})
    assert ab_pick.main([str(res), *_config(tmp_path)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "stage2.trace_schedule=persistent"
    assert "no profile_s1trained / profile_s1trained_graph pair" in out.err


def test_ray_order_is_judged_under_the_launch_in_effect(tmp_path, capsys):
    res = _results(tmp_path, 12.0, 36.0, 30.0)
    doc = _cost(res)
    doc["step_times"]["trained"] += [_step("grid", 40.0, "coherent"), _step("persistent", 30.5, "coherent")]
    _save_cost(res, doc)
    cfg = _config(tmp_path, order="coherent")
    assert ab_pick.main([res, *cfg]) == 0
    out = capsys.readouterr()
    # The persistent launch won (30 vs 36 ms); under it the pixels' order is within the margin of
    # the coherent one (30 vs 30.5): the config's coherent stays, whatever the grid rows say.
    assert out.out.strip() == "stage2.trace_schedule=persistent"
    assert "30.0 ms (pixels) vs 30.5 ms (coherent): within 3%, stays coherent (persistent launch)" in out.err
    doc["step_times"]["trained"][-1]["step_ms"] = 35.0
    _save_cost(res, doc)
    assert ab_pick.main([res, *cfg]) == 0
    assert capsys.readouterr().out.strip() == "stage2.trace_schedule=persistent,stage2.trace_order=pixels"
    # With pixels as the config's order and coherent faster, coherent is printed.
    doc["step_times"]["trained"][-1]["step_ms"] = 25.0
    _save_cost(res, doc)
    assert ab_pick.main([res, *_config(tmp_path, order="pixels")]) == 0
    assert capsys.readouterr().out.strip() == "stage2.trace_schedule=persistent,stage2.trace_order=coherent"


def _stage2_profile(res, folder, ms):
    _write(str(res / folder / "profile_train.json"), {"stage2": {"wall_ms_per_iter": ms}})


def test_sync_free_binning_is_picked_from_the_trained_model_profiles(tmp_path, capsys):
    res = tmp_path / "results"
    _stage2_profile(res, "profile_s2trained_split", 50.1)
    _stage2_profile(res, "profile_s2trained_capbin", 46.0)
    assert ab_pick.main([str(res), *_config(tmp_path)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "stage2.sync_free_binning=true"
    assert "50.10 ms (false) vs 46.00 ms (true)" in out.err
    # Within the margin: not picked; without the pair: said so.
    _stage2_profile(res, "profile_s2trained_capbin", 49.5)
    assert ab_pick.main([str(res), *_config(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == ""
    os.remove(str(res / "profile_s2trained_split" / "profile_train.json"))
    assert ab_pick.main([str(res), *_config(tmp_path)]) == 0
    assert "no profile_s2trained_split / profile_s2trained_capbin pair" in capsys.readouterr().err


def test_the_repository_config_is_the_default(tmp_path, capsys):
    # configs/full_gpu.yaml switches sync-free binning on: a capacity win is no override there.
    res = tmp_path / "results"
    _stage2_profile(res, "profile_s2trained_split", 34.0)
    _stage2_profile(res, "profile_s2trained_capbin", 31.2)
    assert ab_pick.main([str(res)]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "" and "already the config's" in out.err


def test_stage1_sync_free_binning_is_judged_with_the_graphed_loss_head(tmp_path, capsys):
    res = tmp_path / "results"
    for folder, ms in (("profile_s1trained_graph", 9.9), ("profile_s1trained_capbin", 8.9)):
        _write(str(res / folder / "profile_train.json"), {"stage1": {"wall_ms_per_iter": ms}})
    assert ab_pick.main([str(res), *_config(tmp_path, graph="true")]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "stage1.sync_free_binning=true"
    assert "stage1.sync_free_binning: 9.90 ms (false) vs 8.90 ms (true): true won" in out.err


def test_split_grid_is_picked_from_the_step_combos(tmp_path, capsys):
    res = _results(tmp_path, 12.0, 27.0, 26.9)
    doc = _cost(res)
    doc["step_times"]["trained"] += [
        {**_step("grid", 24.0), "trace_split": 4},
        {**_step("grid", 23.8), "trace_split": 5},
    ]
    _save_cost(res, doc)
    cfg = _config(tmp_path, order="pixels")
    assert ab_pick.main([res, *cfg]) == 0
    out = capsys.readouterr()
    # The rows without trace_split are the config's grid (3); 5 is the fastest, by > 3 %.
    assert out.out.strip() == "stage2.trace_split=5"
    assert "stage2.trace_split: 3: 27.0 ms, 4: 24.0 ms, 5: 23.8 ms: 5 won" in out.err
    doc["step_times"]["trained"][-1]["step_ms"] = doc["step_times"]["trained"][-2]["step_ms"] = 26.5
    _save_cost(res, doc)
    assert ab_pick.main([res, *cfg]) == 0
    assert capsys.readouterr().out.strip() == ""


def test_node_width_is_picked_apart_from_the_split_rows(tmp_path, capsys):
    # A width-4 row of the config's grid must not stand in for the binary one (same launch,
    # order, grid), and wins only against it.
    res = _results(tmp_path, 12.0, 27.0, 26.9)
    doc = _cost(res)
    doc["step_times"]["trained"] += [
        {**_step("grid", 24.0), "trace_split": 4},
        {**_step("grid", 22.0), "trace_width": 4},
    ]
    _save_cost(res, doc)
    assert ab_pick.main([res, *_config(tmp_path, order="pixels")]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == "stage2.trace_split=4,stage2.trace_width=4"
    assert "stage2.trace_schedule: 27.0 ms (grid) vs 26.9 ms (persistent)" in out.err
    assert "stage2.trace_width: 2: 27.0 ms, 4: 22.0 ms: 4 won" in out.err

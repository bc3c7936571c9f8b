"""Pick the opt-in speed options that won their A/B in a ``scripts/gpu_ab.sh`` results folder.

Prints the winning config overrides joined by commas (a ``gpu_pipeline.sh`` QUEUE entry's
``:key=value,...`` part; empty when none won) and, on stderr, why for each option:

- ``stage1.graph_loss=true`` when stage 1 of ``profile_800_300k_graph`` is at least ``--margin``
  faster per iteration than ``profile_800_300k`` (steps profile800, profile800_graph);
- ``stage2.trace_schedule=persistent`` when a whole stage-2 step on the trained model with the
  persistent launch beats the grid launch by ``--margin`` (``stage2_trace_cost_cuda.json``, step
  combos ``16:1e-2:sah_split[:persistent]``), else, without that file, when the 300k incoherent
  secondary-ray rows of ``bench_gstrace.json`` do (``sec_incoherent_sah`` vs ``..._persist``);
- ``stage2.sync_free_binning=true`` when stage 2 of ``profile_s2trained_capbin`` (the trained
  model, sync-free capacity binning) is at least ``--margin`` faster per iteration than
  ``profile_s2trained_split`` (the same model and defaults, exact binning; step profile_s2trained);
- ``stage2.trace_order=pixels`` when, under the launch picked, whole stage-2 steps in the pixels'
  order beat the rays sorted (combos ``16:1e-2:sah_split:<schedule>:coherent``, the default order)
  by ``--margin``.

Nothing is picked when the log beside the folder (``../ab.log``) shows a failed tests step: the
options change results only to float summation order, which only their CUDA tests establish.

    python scripts/ab_pick.py out/ab/results
    QUEUE="800:$(python scripts/ab_pick.py $OUT/results)" bash scripts/gpu_pipeline.sh queue
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _load(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _tests_ok(results: str) -> bool | None:
    """True / False from the tests step's exit line in ../ab.log; None without one."""
    log = os.path.join(os.path.dirname(os.path.abspath(results)), "ab.log")
    try:
        text = open(log).read()
    except OSError:
        return None
    if "== tests: exit 0" in text:
        return True
    return False if "== tests: exit" in text else None


def _profile_pick(results, margin, pair, stage, option, labels, missing):
    """``option`` when ``stage`` of the profile folder pair[1] is at least ``margin`` faster per
    iteration (wall) than pair[0]'s; labels name the two in the reason."""
    base, new = (_load(os.path.join(results, d, "profile_train.json")) for d in pair)
    key, name = f"stage{stage}", option.split("=")[0]
    if not base or not new or key not in base or key not in new:
        return None, f"{name}: no {missing} pair"
    a, b = base[key]["wall_ms_per_iter"], new[key]["wall_ms_per_iter"]
    why = f"{name}: stage {stage} {a:.2f} ms ({labels[0]}) vs {b:.2f} ms ({labels[1]}) per iteration"
    return (option if b < (1.0 - margin) * a else None), why


def pick_graph(results: str, margin: float) -> tuple[str | None, str]:
    return _profile_pick(
        results,
        margin,
        ("profile_800_300k", "profile_800_300k_graph"),
        1,
        "stage1.graph_loss=true",
        ("eager", "graphs"),
        "profile800 / profile800_graph",
    )


def pick_schedule(results: str, margin: float) -> tuple[str | None, str]:
    cost = _load(os.path.join(results, "stage2_trace_cost_cuda.json"))
    if cost and cost.get("step_times", {}).get("trained"):
        rows = {
            (r["trace_k"], r["trace_t_min"], r["trace_build"], r.get("trace_schedule", "grid")): r["step_ms"]
            for r in cost["step_times"]["trained"]
            if r.get("trace_order", "pixels") == "pixels"
        }
        grid, pers = (
            rows.get((16, 0.01, "sah_split", "grid")),
            rows.get((16, 0.01, "sah_split", "persistent")),
        )
        if grid is not None and pers is not None:
            why = f"stage2.trace_schedule: stage-2 step {grid:.1f} ms (grid) vs {pers:.1f} ms (persistent)"
            return ("stage2.trace_schedule=persistent" if pers < (1.0 - margin) * grid else None), why
    bench = _load(os.path.join(results, "bench_gstrace.json"))
    if bench:
        rate = {(r["n"], r["rays"]): r["mrays_s"] for r in bench.get("results", [])}
        grid, pers = (
            rate.get((300000, "sec_incoherent_sah")),
            rate.get((300000, "sec_incoherent_sah_persist")),
        )
        if grid and pers:
            why = f"stage2.trace_schedule: 300k rays {grid:.1f} vs {pers:.1f} M/s (grid, persistent)"
            return ("stage2.trace_schedule=persistent" if pers > grid / (1.0 - margin) else None), why
    return None, "stage2.trace_schedule: no stage2cost step combos or bench_gstrace rows"


def pick_order(results: str, margin: float, schedule: str) -> tuple[str | None, str]:
    """The stage-2 ray order that won under the launch schedule picked: coherent is the default,
    so stage2.trace_order=pixels is printed when whole stage-2 steps on the trained model in the
    pixels' order beat the sorted ones by the margin (and nothing otherwise)."""
    cost = _load(os.path.join(results, "stage2_trace_cost_cuda.json"))
    rows = {}
    for r in (cost or {}).get("step_times", {}).get("trained", []):
        if (r["trace_k"], r["trace_t_min"], r["trace_build"]) == (16, 0.01, "sah_split"):
            rows[(r.get("trace_schedule", "grid"), r.get("trace_order", "pixels"))] = r["step_ms"]
    pix, coh = rows.get((schedule, "pixels")), rows.get((schedule, "coherent"))
    if pix is None or coh is None:
        return None, f"stage2.trace_order: no stage2cost step combos for the {schedule} launch"
    why = f"stage2.trace_order: stage-2 step {pix:.1f} ms (pixels) vs {coh:.1f} ms (coherent)"
    why += f", {schedule} launch"
    return ("stage2.trace_order=pixels" if pix < (1.0 - margin) * coh else None), why


def pick_capbin(results: str, margin: float) -> tuple[str | None, str]:
    return _profile_pick(
        results,
        margin,
        ("profile_s2trained_split", "profile_s2trained_capbin"),
        2,
        "stage2.sync_free_binning=true",
        ("exact lists", "capacity"),
        "profile_s2trained split / capbin",
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", help="a gpu_ab.sh results folder ($OUT/results)")
    ap.add_argument(
        "--margin", type=float, default=0.03, help="smallest relative gain that counts (default 3 %%)"
    )
    a = ap.parse_args(argv)
    if not os.path.isdir(a.results):
        print(f"{a.results}: not a folder", file=sys.stderr)
        return 2
    ok = _tests_ok(a.results)
    if ok is False:
        print("the tests step failed: no option picked", file=sys.stderr)
        print("")
        return 0
    picks = []
    for fn in (pick_graph, pick_schedule, pick_capbin):
        choice, why = fn(a.results, a.margin)
        print(f"{why}: {'picked' if choice else 'not picked'}", file=sys.stderr)
        if choice:
            picks.append(choice)
    schedule = "persistent" if "stage2.trace_schedule=persistent" in picks else "grid"
    choice, why = pick_order(a.results, a.margin, schedule)
    print(f"{why}: {'picked' if choice else 'not picked'}", file=sys.stderr)
    if choice:
        picks.append(choice)
    print(",".join(picks))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

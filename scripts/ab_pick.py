"""Pick the speed options that won their A/B in a ``scripts/gpu_ab.sh`` results folder.

Prints, joined by commas, the config overrides whose winning value differs from the config's
(``--config``, default ``configs/full_gpu.yaml``; a ``gpu_pipeline.sh`` QUEUE entry's
``:key=value,...`` part; empty when every winner is already the config's value or no side won
by ``--margin``) and, on stderr, why for each option:

- ``stage1.graph_loss``: stage 1 on the trained model, ``profile_s1trained`` (eager) vs
  ``profile_s1trained_graph`` (loss head as CUDA graphs; step profile_s1trained, which sets the
  option both ways: profile800 runs at the config's value, so it is no A/B of it);
- ``stage1.sync_free_binning``: stage 1 on the trained model with the loss head as graphs,
  ``profile_s1trained_graph`` (exact tile lists) vs ``profile_s1trained_capbin`` (capacity binning);
- ``stage2.trace_schedule``: whole stage-2 steps on the trained model, grid vs persistent launch
  (``stage2_trace_cost_cuda.json``, step combos ``16:1e-2:sah_split[:persistent]``), else, without
  that file, the 300k incoherent secondary-ray rows of ``bench_gstrace.json``
  (``sec_incoherent_sah`` vs ``..._persist``);
- ``stage2.sync_free_binning``: stage 2 of ``profile_s2trained_split`` (the trained model, exact
  tile lists) vs ``profile_s2trained_capbin`` (sync-free capacity binning; step profile_s2trained);
- ``stage2.trace_order``: under the launch in effect after the pick above, whole stage-2 steps in
  the pixels' order vs the rays sorted (combos ``16:1e-2:sah_split:<schedule>[:coherent]``);
- ``stage2.trace_split`` / ``stage2.trace_width``: under the launch and order in effect, the
  fastest split grid / node width of the step combos (``16:1e-2:sah_split:<schedule>:<order>:
  <split>[:<width>]``, the other at the config's value) against the config's value.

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

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)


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


def _defaults(config: str) -> dict[str, object]:
    """The config's values of the options picked here."""
    from irgspp.config import load_config
    from irgspp.train.config import TrainConfig

    c = load_config(TrainConfig, config)
    return {
        "stage1.graph_loss": c.stage1.graph_loss,
        "stage1.sync_free_binning": c.stage1.sync_free_binning,
        "stage2.trace_schedule": c.stage2.trace_schedule,
        "stage2.sync_free_binning": c.stage2.sync_free_binning,
        "stage2.trace_order": c.stage2.trace_order,
        "stage2.trace_split": c.stage2.trace_split,
        "stage2.trace_width": c.stage2.trace_width,
    }


def _fmt(v) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


def _winner(name, values, times, margin, default, unit="ms", fmt="{:.2f}"):
    """(override or None, reason): values[i] timed times[i] (lower is better); a side wins when
    it is at least ``margin`` faster than the other; an override only when it is not ``default``."""
    (va, vb), (ta, tb) = values, times
    win = va if ta < (1.0 - margin) * tb else vb if tb < (1.0 - margin) * ta else None
    sides = (f"{fmt.format(t)} {unit} ({_fmt(v)})" for v, t in zip(values, times, strict=True))
    why = f"{name}: " + " vs ".join(sides)
    if win is None:
        return None, why + f": within {margin:.0%}, stays {_fmt(default)}"
    if win == default:
        return None, why + f": {_fmt(win)} won, already the config's"
    return f"{name}={_fmt(win)}", why + f": {_fmt(win)} won"


def _profile_ms(results, folder, stage):
    doc = _load(os.path.join(results, folder, "profile_train.json"))
    key = f"stage{stage}"
    return doc[key]["wall_ms_per_iter"] if doc and key in doc else None


def _profile_pick(results, margin, default, pairs, stage, name, values):
    """``name`` from the first folder pair in ``pairs`` that both exist: stage ``stage``'s wall time
    per iteration of pair[0] (run with values[0]) vs pair[1] (values[1])."""
    for pair in pairs:
        a, b = (_profile_ms(results, d, stage) for d in pair)
        if a is not None and b is not None:
            return _winner(name, values, (a, b), margin, default)
    return None, f"{name}: no " + " or ".join(f"{p[0]} / {p[1]}" for p in pairs) + " pair"


# On/off options timed by profile_train.py folder pairs (off, on): the stage and the pairs tried.
PROFILE_PAIRS = {
    "stage1.graph_loss": (1, [("profile_s1trained", "profile_s1trained_graph")]),
    "stage1.sync_free_binning": (1, [("profile_s1trained_graph", "profile_s1trained_capbin")]),
    "stage2.sync_free_binning": (2, [("profile_s2trained_split", "profile_s2trained_capbin")]),
}


def pick_profiled(results: str, margin: float, name: str, default: bool = False) -> tuple[str | None, str]:
    stage, pairs = PROFILE_PAIRS[name]
    return _profile_pick(results, margin, default, pairs, stage, name, (False, True))


def _step_rows(results: str, split: int | None = None, width: int = 2) -> dict:
    """{(schedule, order, split, width): step ms} of the split-tree step combos at k 16, T_min
    0.01; a row without trace_split / trace_width (older files) counts as the config's ``split``
    and ``width``."""
    cost = _load(os.path.join(results, "stage2_trace_cost_cuda.json"))
    rows = {}
    for r in (cost or {}).get("step_times", {}).get("trained", []):
        if (r["trace_k"], r["trace_t_min"], r["trace_build"]) == (16, 0.01, "sah_split"):
            sched, order = r.get("trace_schedule", "grid"), r.get("trace_order", "pixels")
            rows[(sched, order, r.get("trace_split", split), r.get("trace_width", width))] = r["step_ms"]
    return rows


def pick_schedule(
    results: str, margin: float, default: str = "grid", split: int | None = None, width: int = 2
) -> tuple[str | None, str]:
    rows = _step_rows(results, split, width)
    grid = rows.get(("grid", "pixels", split, width))
    pers = rows.get(("persistent", "pixels", split, width))
    name = "stage2.trace_schedule"
    if grid is not None and pers is not None:
        return _winner(name, ("grid", "persistent"), (grid, pers), margin, default, fmt="{:.1f}")
    bench = _load(os.path.join(results, "bench_gstrace.json"))
    if bench:
        rate = {(r["n"], r["rays"]): r["mrays_s"] for r in bench.get("results", [])}
        g, p = rate.get((300000, "sec_incoherent_sah")), rate.get((300000, "sec_incoherent_sah_persist"))
        if g and p:
            # Rates: the time per ray is their inverse (shown as ns per ray).
            return _winner(name, ("grid", "persistent"), (1e3 / g, 1e3 / p), margin, default, "ns/ray")
    return None, f"{name}: no stage2cost step combos or bench_gstrace rows"


def pick_order(
    results: str,
    margin: float,
    schedule: str,
    default: str = "pixels",
    split: int | None = None,
    width: int = 2,
) -> tuple[str | None, str]:
    """The stage-2 ray order that won under the launch schedule in effect."""
    rows = _step_rows(results, split, width)
    pix = rows.get((schedule, "pixels", split, width))
    coh = rows.get((schedule, "coherent", split, width))
    name = "stage2.trace_order"
    if pix is None or coh is None:
        return None, f"{name}: no stage2cost step combos for the {schedule} launch"
    choice, why = _winner(name, ("pixels", "coherent"), (pix, coh), margin, default, fmt="{:.1f}")
    return choice, why + f" ({schedule} launch)"


def pick_tree(
    results: str, margin: float, schedule: str, order: str, split: int, width: int, name: str
) -> tuple[str | None, str]:
    """stage2.trace_split or stage2.trace_width (``name``): the fastest value of the step combos
    that vary it (the other at the config's), under the launch and order in effect, printed when
    it beats the config's value by the margin."""
    steps = _step_rows(results, split, width)
    pos, default = (2, split) if name == "stage2.trace_split" else (3, width)
    rows = {}
    for key, ms in steps.items():
        fixed = (schedule, order, split, width)
        if all(key[i] == fixed[i] for i in range(4) if i != pos):
            rows[key[pos]] = ms
    if default not in rows or len(rows) < 2:
        return None, f"{name}: no step combos of other values for the {schedule} launch, {order} order"
    best = min(rows, key=rows.get)
    why = f"{name}: " + ", ".join(f"{v}: {rows[v]:.1f} ms" for v in sorted(rows))
    if best != default and rows[best] < (1.0 - margin) * rows[default]:
        return f"{name}={best}", why + f": {best} won"
    return None, why + f": stays {default}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", help="a gpu_ab.sh results folder ($OUT/results)")
    ap.add_argument(
        "--margin", type=float, default=0.03, help="smallest relative gain that counts (default 3 %%)"
    )
    ap.add_argument(
        "--config",
        default=os.path.join(_ROOT, "configs", "full_gpu.yaml"),
        help="the config the overrides apply to (default configs/full_gpu.yaml)",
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
    d = _defaults(a.config)
    split, width = int(d["stage2.trace_split"]), int(d["stage2.trace_width"])
    picks = []
    for key in (*list(PROFILE_PAIRS)[:2], "stage2.trace_schedule", "stage2.sync_free_binning"):
        if key in PROFILE_PAIRS:
            choice, why = pick_profiled(a.results, a.margin, key, d[key])
        else:
            choice, why = pick_schedule(a.results, a.margin, d[key], split, width)
        print(why, file=sys.stderr)
        if choice:
            picks.append(choice)
    schedule = str(d["stage2.trace_schedule"])
    for p in picks:
        if p.startswith("stage2.trace_schedule="):
            schedule = p.split("=", 1)[1]
    choice, why = pick_order(a.results, a.margin, schedule, d["stage2.trace_order"], split, width)
    print(why, file=sys.stderr)
    if choice:
        picks.append(choice)
    order = choice.split("=", 1)[1] if choice else str(d["stage2.trace_order"])
    for name in ("stage2.trace_split", "stage2.trace_width"):
        choice, why = pick_tree(a.results, a.margin, schedule, order, split, width, name)
        print(why, file=sys.stderr)
        if choice:
            picks.append(choice)
    print(",".join(picks))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

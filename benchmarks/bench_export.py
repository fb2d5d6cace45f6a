"""Tracing, saving and loading every filter's ``torch.export`` step program, and the saved
program's step beside the eager filter's, in one run.

The path measured is :func:`estimators.export.export_step` (what a pipeline deploys), then
``torch.export.save`` and ``torch.export.load``, for each filter and measurement model in
float32 and float64. The step times compare the loaded program with the estimator's own torch
step (``native=False``, the reference the program traces) on the same inputs, scan by scan
with the state carried. Target: tracing under 60 s on 2 cores.

    python benchmarks/bench_export.py                       # every filter, 4 points, 100 tracks
    python benchmarks/bench_export.py --filters KF IMM --json out.json

Prints a table and writes JSON (default benchmarks/results/export.json).
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import torch
from results_io import best_of, write_json  # a sibling module: the scripts run from benchmarks/

TRACE_TARGET_S = 60.0
STEPS = 20


def measure(name: str, build, dtype: torch.dtype, n_points: int, tracks: int, repeats: int) -> dict:
    from estimators import export

    estimator = build().to(dtype)
    start = time.perf_counter()
    program = export.export_step(estimator, n_points=n_points, dtype=dtype)
    traced = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        torch.export.save(program, f"{folder}/step.pt2")
        saved = time.perf_counter() - start
        start = time.perf_counter()
        loaded = torch.export.load(f"{folder}/step.pt2").module()
        load_s = time.perf_counter() - start
    seq = export.example_sequence(estimator, n_points, steps=STEPS, dtype=dtype, tracks=tracks, seed=1)
    steps = [export.step_inputs(seq[:, t], estimator) for t in range(STEPS)]
    n_state = len(estimator.state_keys)

    def run(step):
        state = export.fresh_state(estimator, tracks, dtype)
        for inputs in steps:
            state = step(*inputs, *state)[:n_state]

    estimator.native = False
    eager = export.StepProgram(estimator)
    with torch.no_grad():
        program_s = best_of(repeats, lambda: run(loaded))
        eager_s = best_of(repeats, lambda: run(eager))
    return {"filter": name, "dtype": str(dtype).removeprefix("torch."), "trace_s": traced, "save_s": saved,
            "load_s": load_s, "trace_within_target": traced <= TRACE_TARGET_S,
            "program_track_steps_per_s": tracks * STEPS / program_s,
            "eager_track_steps_per_s": tracks * STEPS / eager_s, "program_over_eager": eager_s / program_s}


def main() -> None:
    from estimators.testing import shipped_filters

    known = shipped_filters()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--filters", nargs="+", choices=list(known), default=list(known),
                        help="which filters to export (default: all)")
    parser.add_argument("--dtypes", nargs="+", choices=["float32", "float64"], default=["float32", "float64"],
                        help="the programs' dtypes (default: both)")
    parser.add_argument("--points", type=int, default=4, help="detections per step the program takes (default 4)")
    parser.add_argument("--tracks", type=int, default=100, help="tracks in the timed steps (default 100)")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many timed runs (default 3)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "export.json",
                        help="where to write the results")
    args = parser.parse_args()
    torch.manual_seed(0)
    rows = []
    print(f"{'filter':30s} {'dtype':8s} {'trace s':>8s} {'save s':>7s} {'load s':>7s} {'program/eager':>14s}")
    for name in args.filters:
        for dtype in args.dtypes:
            row = measure(name, known[name], getattr(torch, dtype), args.points, args.tracks, args.repeats)
            rows.append(row)
            print(f"{name:30s} {dtype:8s} {row['trace_s']:8.1f} {row['save_s']:7.2f} {row['load_s']:7.2f} "
                  f"{row['program_over_eager']:13.2f}x", flush=True)
    slowest = max(rows, key=lambda r: r["trace_s"])
    print(f"slowest trace: {slowest['filter']} {slowest['dtype']} {slowest['trace_s']:.1f} s "
          f"({slowest['trace_s'] / TRACE_TARGET_S:.2f} of the {TRACE_TARGET_S:.0f} s target)")
    write_json(args.json, {"machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                           "points": args.points, "tracks": args.tracks, "steps": STEPS, "rows": rows})


if __name__ == "__main__":
    main()

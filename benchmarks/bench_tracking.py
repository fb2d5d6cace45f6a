"""The tracking layer's scan: predict every track once, gate, associate (ms per scan).

A scene of N targets (CV motion, KF or the 4-model IMM, the default (x, y, vx, vy) model) in
a square whose side grows with √N (a constant density, as a radar's field of view fills), a
detection per target and as many clutter points: per scan, ``tracking.predict_tracks``,
``tracking.gate`` (99% chi-square gate) with the grid pre-gate and, side by side in the same
run, with every pair computed (the hand-written all-pairs gating a pipeline writes today),
then ``tracking.gnn``. This is the path a tracker built on the layer takes; the filters'
update after association is not part of it yet.

    python benchmarks/bench_tracking.py                       # N = 10, 100, 1000, 10000
    python benchmarks/bench_tracking.py --sizes 100 --json out.json

Prints a table and writes JSON (default benchmarks/results/tracking.json).
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import torch
from results_io import write_json  # a sibling module: the scripts run from benchmarks/

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from estimators import IMM, KalmanFilter, keys  # noqa: E402
from tracking import gate, gnn, predict_tracks  # noqa: E402

DENSITY = 1e-3  # targets per m²: 10 targets in a 100 m square


def scene(n: int, estimator, generator: torch.Generator):
    side = math.sqrt(n / DENSITY)
    x = torch.cat([torch.rand(n, 2, generator=generator) * side, torch.randn(n, 2, generator=generator) * 8,
                   torch.zeros(n, 2)], -1)
    P = torch.diag(torch.tensor([1.0, 1.0, 4.0, 4.0, 1.0, 1.0])).expand(n, 6, 6)
    if isinstance(estimator, IMM):
        r = len(estimator.models)
        state = {keys.IMM_PROBABILITIES: torch.full((n, r), 1 / r), keys.IMM_STATE: x[:, None].expand(n, r, 6),
                 keys.IMM_COVARIANCE: P[:, None].expand(n, r, 6, 6)}
    else:
        state = {keys.POSTERIOR_STATE: x, keys.POSTERIOR_COVARIANCE: P}
    dt = 0.1
    own = x[:, :4] + torch.cat([x[:, 2:4] * dt, torch.zeros(n, 2)], -1) + torch.randn(n, 4, generator=generator) * 0.5
    clutter = torch.cat([torch.rand(n, 2, generator=generator) * side, torch.randn(n, 2, generator=generator) * 8], -1)
    z = torch.cat([own, clutter])
    return state, torch.tensor(dt), z, (torch.eye(4) * 0.25).expand(len(z), 4, 4)


def best_ms(repeats: int, run) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return 1000 * best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000, 10000], help="numbers of targets N")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per figure; the best is kept")
    parser.add_argument("--all-pairs-limit", type=int, default=1000,
                        help="largest N at which the all-pairs gating is also timed (its memory grows as N²)")
    parser.add_argument("--json", default=str(Path(__file__).parent / "results" / "tracking.json"), help="output file")
    args = parser.parse_args()
    torch.set_num_threads(min(2, torch.get_num_threads()))
    rows = []
    for name, estimator in (("KF", KalmanFilter()), ("IMM-4", IMM())):
        for n in args.sizes:
            state, dt, z, R = scene(n, estimator, torch.Generator().manual_seed(n))
            prediction = predict_tracks(estimator, state, dt)
            pairs = gate(estimator, prediction, z, R)
            row = {"filter": name, "targets": n, "detections": len(z), "gated_pairs": len(pairs.track),
                   "predict_ms": best_ms(args.repeats, lambda: predict_tracks(estimator, state, dt)),
                   "gate_ms": best_ms(args.repeats, lambda: gate(estimator, prediction, z, R)),
                   "gnn_ms": best_ms(args.repeats, lambda: gnn(pairs, n, len(z)))}
            if n <= args.all_pairs_limit:
                row["gate_all_pairs_ms"] = best_ms(max(1, args.repeats // 2),
                                                   lambda: gate(estimator, prediction, z, R, pre_gate=False))
                row["pre_gate_speedup"] = row["gate_all_pairs_ms"] / row["gate_ms"]
            row["scan_ms"] = row["predict_ms"] + row["gate_ms"] + row["gnn_ms"]
            rows.append(row)
            print(f"{name:6s} N={n:6d} M={len(z):6d} pairs={len(pairs.track):6d}  predict {row['predict_ms']:8.2f} ms  "
                  f"gate {row['gate_ms']:8.2f} ms (all pairs {row.get('gate_all_pairs_ms', float('nan')):9.2f} ms, "
                  f"{row.get('pre_gate_speedup', float('nan')):6.1f}x)  gnn {row['gnn_ms']:7.2f} ms  "
                  f"scan {row['scan_ms']:8.2f} ms", flush=True)
    write_json(args.json, {"machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                           "torch": torch.__version__, "rows": rows})


if __name__ == "__main__":
    main()

"""The tracking layer's scan, and the whole tracker per scan (ms), beside Stone Soup's.

A scene of N targets (CV motion, KF or the 4-model IMM, the default (x, y, vx, vy) model) in
a square whose side grows with √N (a constant density, as a radar's field of view fills), a
detection per target and as many clutter points: per scan, ``tracking.predict_tracks``,
``tracking.gate`` (99% chi-square gate) with the grid pre-gate and, side by side in the same
run, with every pair computed (the hand-written all-pairs gating a pipeline writes today),
then ``tracking.gnn``.

Then the whole ``tracking.Tracker`` (the product's tracker: predict, gate, GNN or JPDA, update,
M-of-N confirmation, deletion, births) on scans of N targets driving straight at 10 m/s in
random directions, seen with probability 0.9, with Poisson(N) clutter points: its ms per scan
and the mean GOSPA (c = 10 m, p = 2) of its confirmed tracks from scan 5 on. With
``--stonesoup``, on the same scans: Stone Soup 1.9's ``MultiTargetTracker`` with the same
logic (``tests/tracking/stonesoup_mirror.py``: confirmed at the 3rd update, confirmed tracks
associated first, GNN of least Mahalanobis distance with a miss at the gate's, deletion after
3 misses, 2 for a tentative track) beside ``Tracker`` with those settings, KF and IMM. And
the tests' scene of eight crossing targets, three of them turning, on three seeds: the mean
GOSPA of the tracker with a CV and a CA Kalman filter and with the IMM.

    python benchmarks/bench_tracking.py                       # N = 10, 100, 1000, 10000
    python benchmarks/bench_tracking.py --stonesoup            # and Stone Soup at N = 10, 100
    python benchmarks/bench_tracking.py --sizes 100 --json out.json

Prints a table and writes JSON (default benchmarks/results/tracking.json).
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time as time_module  # `time` is a scan's time stamp below
from pathlib import Path

import torch
from results_io import best_of, write_json  # a sibling module: the scripts run from benchmarks/

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from estimators import IMM, KalmanFilter, keys  # noqa: E402
from estimators import ConstantVelocity  # noqa: E402
from tracking import Tracker, gate, gnn, gospa, predict_tracks  # noqa: E402

STONE_SOUP_LOGIC = dict(confirm_hits=3, confirm_window=None, max_misses=3, tentative_misses=2, confirmed_first=True,
                        association="least_distance")
NOISE_STD = torch.tensor([0.7, 0.7, 0.5, 0.5], dtype=torch.float64)

DENSITY = 1e-3  # targets per m²: 10 targets in a 100 m square
# The clutter's density in (x, y, vx, vy): N points per N / DENSITY m², velocities N(0, 10²) per axis.
JPDA_SETTINGS = dict(association="jpda", detection_probability=0.9, clutter_density=DENSITY / (2 * math.pi * 10**2))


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


def tracker_scans(n: int, scans: int, seed: int, dt: float = 0.1) -> list:
    """``(time, truth [N, 4], z [M, 4], R [M, 4, 4])`` per scan (float64)."""
    generator = torch.Generator().manual_seed(seed)
    side = math.sqrt(n / DENSITY)
    position = torch.rand(n, 2, generator=generator, dtype=torch.float64) * side
    heading = torch.rand(n, generator=generator, dtype=torch.float64) * 2 * math.pi
    velocity = 10.0 * torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    out = []
    for scan in range(scans):
        position = position + velocity * dt
        truth = torch.cat([position, velocity], -1)
        seen = torch.rand(n, generator=generator, dtype=torch.float64) < 0.9
        own = truth[seen] + torch.randn(int(seen.sum()), 4, generator=generator, dtype=torch.float64) * NOISE_STD
        n_clutter = int(torch.poisson(torch.tensor(float(n)), generator=generator))
        clutter = torch.cat([torch.rand(n_clutter, 2, generator=generator, dtype=torch.float64) * side,
                             torch.randn(n_clutter, 2, generator=generator, dtype=torch.float64) * 10], -1)
        z = torch.cat([own, clutter])
        out.append((scan * dt, truth, z, torch.diag(NOISE_STD**2).expand(len(z), 4, 4)))
    return out


def run_tracker(step, scans: list, positions) -> dict:
    """ms per scan (from scan 5 on) and mean GOSPA of the confirmed tracks (from scan 5 on)."""
    seconds, errors = [], []
    for scan, (time, truth, z, R) in enumerate(scans):
        start = time_module.perf_counter()
        tracks = step(time, z, R)
        elapsed = time_module.perf_counter() - start
        if scan >= 5:
            seconds.append(elapsed)
            errors.append(gospa(truth[:, :2], positions(tracks), c=10.0)["gospa"])
    return {"ms_per_scan": 1000 * sum(seconds) / len(seconds), "gospa": sum(errors) / len(errors)}


def ours(estimator, settings: dict):
    tracker, holder = Tracker(estimator, **settings), {"tracks": None}

    def step(time, z, R):
        holder["tracks"] = tracker.step(holder["tracks"], time, z, R)
        return holder["tracks"]
    return step


def confirmed_positions(tracks):
    return tracks.select(tracks.confirmed).position


def best_ms(repeats: int, run) -> float:
    return 1000 * best_of(repeats, run)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000, 10000], help="numbers of targets N")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per figure; the best is kept")
    parser.add_argument("--all-pairs-limit", type=int, default=1000,
                        help="largest N at which the all-pairs gating is also timed (its memory grows as N²)")
    parser.add_argument("--scans", type=int, default=25, help="scans per tracker run")
    parser.add_argument("--stonesoup", action="store_true", help="also run Stone Soup's tracker on the same scans")
    parser.add_argument("--stonesoup-sizes", type=int, nargs="+", default=[10, 100], help="N for the Stone Soup runs")
    parser.add_argument("--stonesoup-scans", type=int, default=12, help="scans per Stone Soup run")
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
    trackers = []
    for n in args.sizes:
        scans = tracker_scans(n, args.scans, seed=n)
        for name, estimator in (("KF", KalmanFilter(ConstantVelocity(2.0)).double()), ("IMM-4", IMM().double())):
            gnn_row = None
            for association, settings in (("GNN", {}), ("JPDA", JPDA_SETTINGS)):
                row = {"tracker": f"Tracker {name}, {association}", "targets": n,
                       **run_tracker(ours(estimator, settings), scans, confirmed_positions)}
                gnn_row = gnn_row or row
                row["time_over_gnn"] = row["ms_per_scan"] / gnn_row["ms_per_scan"]
                trackers.append(row)
                print(f"{row['tracker']:28s} N={n:6d}  {row['ms_per_scan']:9.2f} ms per scan ({row['time_over_gnn']:.2f}x "
                      f"the GNN's)  GOSPA {row['gospa']:7.3f}", flush=True)
    # Turning targets: the tests' crossing scene (8 targets, 3 turning at 0.2-0.3 rad/s, P_D 0.9, clutter).
    from tests.tracking.test_tracker import _scenario as crossing_scene

    turning = {}
    for name, make in (("KF CV", lambda: KalmanFilter(ConstantVelocity(2.0))), ("KF CA", KalmanFilter), ("IMM-4", IMM)):
        turning[name] = [run_tracker(ours(make().double(), {}), crossing_scene(seed, scans=80), confirmed_positions)["gospa"]
                         for seed in range(3)]
        print(f"turning targets, Tracker {name:6s}: mean GOSPA per seed {[round(g, 3) for g in turning[name]]}", flush=True)
    if args.stonesoup:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tracking"))
        from stonesoup_mirror import positions, stone_soup_tracker

        for n in args.stonesoup_sizes:
            scans = tracker_scans(n, args.stonesoup_scans, seed=n)
            theirs = stone_soup_tracker(ConstantVelocity(2.0), [(t, z, R) for t, _, z, R in scans], gate_probability=0.99,
                                        confirm_hits=3, max_misses=3, tentative_misses=2, initial_acceleration_std=3.0)
            stone = run_tracker(lambda time, z, R: next(theirs)[1], scans, positions)
            results = {"Stone Soup KF": stone}
            for name, estimator in (("KF", KalmanFilter(ConstantVelocity(2.0)).double()), ("IMM-4", IMM().double())):
                results[f"Tracker {name}, Stone Soup's logic"] = run_tracker(ours(estimator, STONE_SOUP_LOGIC), scans,
                                                                              confirmed_positions)
            for name, result in results.items():
                row = {"tracker": name, "targets": n, **result,
                       "speedup_over_stone_soup": stone["ms_per_scan"] / result["ms_per_scan"],
                       "gospa_over_stone_soup": result["gospa"] / stone["gospa"]}
                trackers.append(row)
                print(f"{name:36s} N={n:6d}  {row['ms_per_scan']:9.2f} ms per scan ({row['speedup_over_stone_soup']:7.1f}x "
                      f"Stone Soup's)  GOSPA {row['gospa']:7.3f} ({row['gospa_over_stone_soup']:.4f} of Stone Soup's)",
                      flush=True)
    write_json(args.json, {"machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                           "torch": torch.__version__, "rows": rows, "trackers": trackers,
                           "turning_gospa_per_seed": turning})


if __name__ == "__main__":
    main()

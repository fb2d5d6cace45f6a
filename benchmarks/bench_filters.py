"""Kalman filter and 4-model IMM throughput (track-steps/s) beside filterpy, with peak memory.

Two implementations of kalmanbench's step are measured: ``native``, the fused CPU kernel
(estimators/kernels/filters.cpp, what an estimator runs on the CPU when no gradient is
needed), and ``torch``, the differentiable reference (``native=False``; ``--compile``
runs it through torch.compile).

Each configuration runs in a fresh subprocess so that its peak resident memory is its own.
Tracks are filtered scan by scan (one ``forward`` per step, state carried, outputs not
kept), as a tracking pipeline runs them; the peers' loops keep nothing either. Beside it, in
the same process, ``rollout`` over the whole ``[N, T]`` sequence with every output kept (the
path of ``kalmanbench test``, ``predict`` and ``study``), and with ``out_keys`` the state
only (what a tracker keeps); both run on the ``filter_sequence`` operator.
filterpy loops over tracks in Python, so its rate does not depend on N: it is measured on a
subset of the same tracks and quoted per track-step.

    python benchmarks/bench_filters.py                 # N = 1k, 10k, 100k; f32 and f64
    python benchmarks/bench_filters.py --sizes 1000 --json out.json
    python benchmarks/bench_filters.py --impls torch --compile --sizes 10000 100000

Prints a table and writes JSON (default benchmarks/results/filters.json).
"""

from __future__ import annotations

import recipes  # noqa: F401  (first: the product's process settings, as under the kalmanbench command)

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch
from results_io import write_json  # a sibling module: the scripts run from benchmarks/

STEPS = 100
N_POINTS = 1  # one 4-D point per step, the peers' setting (docs/design.md "Speed")
# Bytes a rollout's kept outputs and the two copies of the inputs may take: 60% of the
# machine's memory (14 GB on 24 GB machines), leaving room for the rest of the process.
ROLLOUT_MEMORY = int(0.6 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
INPUT_NUMBERS = 23  # per track-step: z 4, R 16, and mask, dt, is_init (one each, counted as numbers)


def make_estimator(name: str, dtype: torch.dtype, compile: bool, native: bool):
    from estimators import IMM, KalmanFilter

    estimator = (KalmanFilter if name == "kf" else IMM)(validate=False, compile=compile, native=native)
    return estimator.to(dtype)


def scan_by_scan(estimator, steps: list) -> None:
    """What a tracking pipeline does: one forward per scan, the state carried, nothing kept."""
    carried = None
    for step in steps:
        step = step.clone(False)
        if carried is not None:
            step.update(carried)
        carried = estimator(step).select(*estimator.state_keys)


def run_ours(name: str, impl: str, n_tracks: int, dtype_name: str, repeats: int, compile: bool) -> dict:
    from estimators import keys
    from estimators.testing import random_sequence

    dtype = getattr(torch, dtype_name)
    # Throughput does not depend on the numbers: make at most 10k tracks and tile them, so
    # generating the data does not dominate the peak memory.
    made = min(n_tracks, 10_000)
    seq = random_sequence(batch=made, steps=STEPS, n_points=N_POINTS, dtype=dtype, seed=0, missed_probability=0.05)
    tiles = -(-n_tracks // made)
    steps = [torch.cat([seq[:, t].select(*keys.STEP_INPUT_KEYS)] * tiles)[:n_tracks].contiguous() for t in range(STEPS)]
    del seq
    estimator = make_estimator(name, dtype, compile, native=impl == "native")
    if impl == "native":
        from estimators.ops import library

        if not library.available():  # else the torch path would run and be reported as native
            raise SystemExit("the native kernel is unavailable here (see the warning above)")
    from estimators import rollout

    # rollout keeps every output of every step (about 110 numbers a track-step for the KF, 290
    # for the IMM), or with out_keys only the state a tracker carries (42 and 172): each is
    # measured where it fits in ROLLOUT_MEMORY with the inputs twice (per step, and [N, T]).
    numbers = {"all": 110 if name == "kf" else 290, "state": 42 if name == "kf" else 172}
    fits = {what: (count + 2 * INPUT_NUMBERS) * n_tracks * STEPS * torch.finfo(dtype).bits // 8 <= ROLLOUT_MEMORY
            for what, count in numbers.items()}
    sequence = torch.stack(steps, 1) if any(fits.values()) else None  # [N, T] for rollout, the same data
    out_keys = {"all": None, "state": list(estimator.state_keys)}
    with torch.no_grad():
        scan_by_scan(estimator, steps[:3])  # warm-up (and, with --compile, the compilation)
        if sequence is not None:
            rollout(estimator, sequence[:, :3])
        times, rollout_times = [], {"all": [], "state": []}
        for _ in range(repeats):
            start = time.perf_counter()
            scan_by_scan(estimator, steps)
            times.append(time.perf_counter() - start)
            for what in ("all", "state"):
                if fits[what]:
                    start = time.perf_counter()
                    rollout(estimator, sequence, out_keys=out_keys[what])
                    rollout_times[what].append(time.perf_counter() - start)
    best = min(times)
    best_rollout, best_state = (min(rollout_times[what], default=float("nan")) for what in ("all", "state"))
    return {
        "impl": impl,
        "filter": name,
        "dtype": dtype_name,
        "n_tracks": n_tracks,
        "seconds": best,
        "track_steps_per_s": n_tracks * STEPS / best,
        "rollout_track_steps_per_s": n_tracks * STEPS / best_rollout,
        "rollout_vs_scan_by_scan": best / best_rollout,
        "rollout_state_track_steps_per_s": n_tracks * STEPS / best_state,
        "rollout_state_vs_scan_by_scan": best / best_state,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def run_filterpy(name: str, n_tracks: int) -> dict:
    import numpy as np
    from filterpy.kalman import IMMEstimator
    from filterpy.kalman import KalmanFilter as FKF

    from estimators import keys
    from estimators.imm import default_models, uniform_transition
    from estimators.motion import ConstantAcceleration
    from estimators.testing import random_sequence

    seq = random_sequence(batch=n_tracks, steps=STEPS, n_points=1, dtype=torch.float64, seed=0, missed_probability=0.0)
    z = seq[keys.MEASUREMENT_Z][:, :, 0].numpy()
    R = seq[keys.MEASUREMENT_R][:, :, 0].numpy()
    dt = seq[keys.DT].numpy()
    models = default_models() if name == "imm" else [ConstantAcceleration()]
    models = [m.double() for m in models]
    # F and Q precomputed outside the timed loop: the loop times filterpy's own work.
    FQ = [[(F.numpy(), Q.numpy()) for F, Q in zip(*m(torch.from_numpy(dt).reshape(-1)))] for m in models]
    H = np.hstack([np.eye(4), np.zeros((4, 2))])
    start = time.perf_counter()
    for b in range(n_tracks):
        filters = []
        for _ in models:
            f = FKF(dim_x=6, dim_z=4)
            f.x = np.concatenate([z[b, 0], np.zeros(2)])
            f.P = np.diag([1.0, 1, 1, 1, 9, 9])
            f.H = H
            filters.append(f)
        imm = IMMEstimator(filters, np.full(len(models), 1 / len(models)), np.array(uniform_transition(len(models)))) if name == "imm" else None
        for t in range(1, STEPS):
            i = b * STEPS + t
            for f, fq in zip(filters, FQ):
                f.F, f.Q = fq[i]
                f.R = R[b, t]
            if imm is None:
                filters[0].predict()
                filters[0].update(z[b, t])
            else:
                imm.predict()
                imm.update(z[b, t])
    seconds = time.perf_counter() - start
    return {"impl": "filterpy", "filter": name, "dtype": "float64", "n_tracks": n_tracks, "seconds": seconds,
            "track_steps_per_s": n_tracks * (STEPS - 1) / seconds}


def child(args) -> None:
    if args.impl == "filterpy":
        result = run_filterpy(args.filter, args.n_tracks)
    else:
        result = run_ours(args.filter, args.impl, args.n_tracks, args.dtype, args.repeats, args.compile)
    print(json.dumps(result))


def spawn(*argv: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", *argv], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000],
                        help="numbers of tracks N (default: 1000 10000 100000)")
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"], help="dtypes (default: float32 float64)")
    parser.add_argument("--filters", nargs="+", default=["kf", "imm"], help="filters: kf, imm (default: kf imm)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed runs per configuration, the fastest kept (default: %(default)s)")
    parser.add_argument("--filterpy-tracks", type=int, default=100, help="tracks filterpy loops over")
    parser.add_argument("--impls", nargs="+", default=["native", "torch"], choices=["native", "torch"],
                        help="paths measured: the native kernels, the torch step (default: native torch)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the torch step (compile time excluded)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "filters.json",
                        help="where the results are written (default: benchmarks/results/filters.json)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--impl", default="native", help=argparse.SUPPRESS)
    parser.add_argument("--filter", default="kf", help=argparse.SUPPRESS)
    parser.add_argument("--n-tracks", type=int, default=1000, help=argparse.SUPPRESS)
    parser.add_argument("--dtype", default="float32", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args)

    results = []
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.processor() or platform.machine()}")
    print(f"{'filter':6} {'impl':14} {'dtype':8} {'N':>7} {'track-steps/s':>14} {'x filterpy':>11} {'peak RSS MB':>12} "
          f"{'rollout':>14} {'x scan-by-scan':>15} {'rollout state':>14} {'x scan-by-scan':>15}")
    for name in args.filters:
        reference = spawn("--impl", "filterpy", "--filter", name, "--n-tracks", str(args.filterpy_tracks))
        results.append(reference)
        print(f"{name:6} {'filterpy':14} {'float64':8} {'(loop)':>7} {reference['track_steps_per_s']:14,.0f} {1.0:11.1f} {'':>12}")
        for impl in args.impls:
            compiled = args.compile and impl == "torch"
            label = impl + ("+compile" if compiled else "")
            for dtype in args.dtypes:
                for n in args.sizes:
                    r = spawn("--impl", impl, "--filter", name, "--n-tracks", str(n), "--dtype", dtype,
                              "--repeats", str(args.repeats), *(["--compile"] if compiled else []))
                    r["compiled"] = compiled
                    r["ratio_vs_filterpy"] = r["track_steps_per_s"] / reference["track_steps_per_s"]
                    results.append(r)
                    print(f"{name:6} {label:14} {dtype:8} {n:7d} {r['track_steps_per_s']:14,.0f} "
                          f"{r['ratio_vs_filterpy']:11.1f} {r['peak_rss_mb']:12.0f} {r['rollout_track_steps_per_s']:14,.0f} "
                          f"{r['rollout_vs_scan_by_scan']:15.2f} {r['rollout_state_track_steps_per_s']:14,.0f} "
                          f"{r['rollout_state_vs_scan_by_scan']:15.2f}")
    targets = []
    for name, target in (("kf", 5e6), ("imm", 1e6)):  # the issue's: float32 at N = 100k, native
        hit = [r for r in results if r["filter"] == name and r["impl"] == "native" and r["dtype"] == "float32" and r["n_tracks"] == 100_000]
        if hit:
            rate = hit[0]["track_steps_per_s"]
            targets.append({"filter": name, "target": target, "reached": rate, "met": rate >= target})
            print(f"target {name} float32 N=100k: {rate:,.0f} track-steps/s against {target:,.0f}: {'met' if rate >= target else 'NOT met'}")
    write_json(args.json, {"torch": torch.__version__, "threads": torch.get_num_threads(), "steps": STEPS,
                           "results": results, "targets": targets})


if __name__ == "__main__":
    main()

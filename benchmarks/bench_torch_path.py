"""The torch path (what runs without the kernels: CUDA, no compiler, ``native=False``, and the
step of every measurement model but the default) against the kernels, and before/after a change.

Measured, each in a fresh subprocess per source tree (so before and after run the same script
side by side, on the same machine, in one run):

* ``rollout``, no gradient, every output (the path of ``kalmanbench test`` and ``study``): the
  KF and the 4-model IMM on the torch path (``native=False``) and on the kernels, at 32 tracks
  x 100 steps x 4 points and at 100k tracks x 20 steps x 1 point;
* ``scan by scan``: one ``forward`` per step, the state carried (a tracking pipeline), torch path;
* the EKF on raw radar detections (``RadarDetection``, no kernel serves it) through ``rollout``;
* the training step on the torch path: rollout of the posterior state, a squared-error loss and
  backward, batch 32, T = 100, 4 points (``kalmanbench fit`` runs the same rollout).

``--baseline REV`` adds the same measurements on a git worktree of REV (e.g. the commit before a
change) and prints after/before ratios. ``--device cuda`` runs the torch rows on a GPU (with
``--sizes`` for its larger batches).

    python benchmarks/bench_torch_path.py
    python benchmarks/bench_torch_path.py --baseline 99e63f8 --json benchmarks/results/torch_path.json
    python benchmarks/bench_torch_path.py --device cuda --sizes 32 100000 1000000

Prints a table and writes JSON (default benchmarks/results/torch_path.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _best(repeats: int, run) -> float:
    run()  # warm-up: kernel load, first-call allocation
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def measure(device: str, sizes: list[int], repeats: int) -> dict:
    """Every row on the tree this process imports (run in a subprocess per tree)."""
    import torch
    from bench_filters import scan_by_scan  # a sibling module: the pipeline's loop, as the KF/IMM benchmark's

    from estimators import IMM, KalmanFilter, keys, rollout
    from estimators.measurements import RadarDetection
    from estimators.testing import random_radar_sequence, random_sequence

    torch.manual_seed(0)
    rows = {}
    for n in sizes:
        steps, points = (100, 4) if n <= 1000 else (20, 1)
        seq = random_sequence(batch=min(n, 10_000), steps=steps, n_points=points, seed=0, missed_probability=0.05)
        seq = torch.cat([seq] * -(-n // seq.batch_size[0]))[:n].to(device)
        for name, make in (("KF", KalmanFilter), ("IMM-4", IMM)):
            for impl in ("torch", "native") if device == "cpu" else ("torch",):
                estimator = make(native=impl == "native").to(device)
                with torch.no_grad():
                    seconds = _best(repeats, lambda: rollout(estimator, seq))
                rows[f"{name} rollout {impl} N={n}"] = n * steps / seconds
            if n <= 1000 or device != "cpu":
                estimator = make(native=False).to(device)
                step_tds = [seq[:, t].select(*keys.STEP_INPUT_KEYS) for t in range(steps)]
                with torch.no_grad():
                    rows[f"{name} scan-by-scan torch N={n}"] = n * steps / _best(
                        repeats, lambda: scan_by_scan(estimator, step_tds))
    radar = random_radar_sequence(batch=32, steps=100).to(device)
    ekf = KalmanFilter(measurement=RadarDetection()).to(device)
    with torch.no_grad():
        rows["EKF radar rollout N=32"] = 32 * 100 / _best(repeats, lambda: rollout(ekf, radar))
    batch = random_sequence(batch=32, steps=100, n_points=4, seed=1).to(device)
    for name, make in (("KF", KalmanFilter), ("IMM-4", IMM)):
        estimator = make(native=False).to(device)
        for parameter_name, p in estimator.named_parameters():
            # The noise and the Markov matrix: what every tree learns (turn rates, "omega", came later).
            if p.dtype.is_floating_point and not parameter_name.endswith("omega"):
                p.requires_grad_(True)
        estimator.float()

        def train_step():
            out = rollout(estimator, batch, out_keys=[keys.POSTERIOR_STATE])
            loss = (out[keys.POSTERIOR_STATE][..., :4] - batch[keys.TARGET_STATE][..., :4]).square().mean()
            loss.backward()

        rows[f"{name} training step torch B=32 (seq/s)"] = 32 / _best(repeats, train_step)
    return rows


def _run_tree(tree: Path, args) -> dict:
    """:func:`measure` in a subprocess importing ``tree``'s packages."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    code = (f"import sys, json; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_torch_path as b; "
            f"print('RESULT', json.dumps(b.measure({args.device!r}, {args.sizes!r}, {args.repeats})))")
    done = subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"measuring {tree} failed:\n{done.stderr[-3000:]}")
    line = next(line for line in done.stdout.splitlines() if line.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", help="a git revision to measure beside the working tree (a temporary worktree)")
    parser.add_argument("--device", default="cpu", help="the torch rows' device (cpu or cuda)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 100_000], help="track counts")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats of each row (the best is kept)")
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "torch_path.json"), help="where to write")
    args = parser.parse_args()
    results = {"after": _run_tree(ROOT, args)}
    if args.baseline:
        with tempfile.TemporaryDirectory() as tmp:
            tree = Path(tmp) / "baseline"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), args.baseline], check=True,
                           capture_output=True)
            try:
                results["before"] = _run_tree(tree, args)
            finally:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)
    print(f"{'row':46} {'after':>14} {'before':>14} {'after/before':>13}")
    for row, value in results["after"].items():
        before = results.get("before", {}).get(row)
        ratio = f"{value / before:13.2f}" if before else f"{'':13}"
        print(f"{row:46} {value:14,.0f} {before or float('nan'):14,.0f} {ratio}")
    from results_io import write_json

    write_json(args.json, {"machine": platform.processor() or platform.machine(), "device": args.device,
                           "baseline": args.baseline, **results})


if __name__ == "__main__":
    main()

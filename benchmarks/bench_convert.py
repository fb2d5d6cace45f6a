"""Conversion throughput (points/s) and peak memory, against the targets of issue 3.

Simulates the ``paper`` corpus once (if absent), then converts growing subsets of its
sequences, each in a fresh subprocess whose whole process tree (the pool workers too)
is sampled for resident memory every 20 ms. Prints points/s with its ratio to the 2M
points/s target, peak memory with its ratio to the 2 GB bound, and extrapolates to a
RadarScenes-size corpus (1e8 points) from a least-squares fit ``t = a + b N``.

Usage:
    python benchmarks/bench_convert.py [--root /tmp/kb_bench] [--workers 2]
        [--fractions 0.25 0.5 1.0] [--preset paper]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TARGET_POINTS_PER_S = 2e6
MEMORY_BOUND_MB = 2048
RADARSCENES_POINTS = 1e8

_CHILD = """
import json, sys, time
sys.path.insert(0, {repo!r})
from datamodules.convert import convert_dataset
start = time.perf_counter()
manifest = convert_dataset({src!r}, {dst!r}, window=100, workers={workers}, sequences={sequences!r})
elapsed = time.perf_counter() - start
print(json.dumps({{"seconds": elapsed, "points": manifest["points"]["read"], "windows": manifest["windows"],
                   "splits": {{k: v["windows"] for k, v in manifest["splits"].items()}}}}))
"""


def _tree_rss_kb(root_pid: int) -> int:
    """Resident memory of a process and all its descendants (from /proc), in kB."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as handle:
                fields = handle.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{entry}/statm") as handle:
                pages = int(handle.read().split()[1])
        except (OSError, IndexError, ValueError):
            continue
        pid = int(entry)
        children.setdefault(int(fields[1]), []).append(pid)
        rss[pid] = pages * os.sysconf("SC_PAGE_SIZE") // 1024
    total, stack = 0, [root_pid]
    while stack:
        pid = stack.pop()
        total += rss.get(pid, 0)
        stack.extend(children.get(pid, []))
    return total


def measure(src: Path, sequences: list[str], workers: int) -> dict:
    """Convert ``sequences`` of ``src`` in a subprocess; wall time and peak tree RSS."""
    dst = Path(tempfile.mkdtemp(prefix="kb_convert_"))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    code = _CHILD.format(repo=str(REPO), src=str(src), dst=str(dst / "out"), workers=workers, sequences=sequences)
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    peak = 0
    stop = threading.Event()

    def sample():
        nonlocal peak
        while not stop.is_set():
            peak = max(peak, _tree_rss_kb(process.pid))
            time.sleep(0.02)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    out, _ = process.communicate()
    stop.set()
    sampler.join()
    shutil.rmtree(dst, ignore_errors=True)
    if process.returncode != 0:
        raise RuntimeError(f"conversion failed with exit status {process.returncode}")
    result = json.loads(out.strip().splitlines()[-1])
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    result["peak_mb"] = peak / 1024
    # CPU seconds of the whole tree (pool workers are reaped by the child, so included).
    result["cpu_seconds"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="/tmp/kb_bench",
                        help="folder the corpus is simulated into, once (default: %(default)s)")
    parser.add_argument("--preset", default="paper", help="simulation preset of the corpus (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="simulation seed (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=2, help="conversion processes (default: %(default)s)")
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.25, 0.5, 1.0],
                        help="fractions of the corpus's sequences converted, one run each (default: 0.25 0.5 1.0)")
    args = parser.parse_args(argv)

    from datamodules.radarscenes import RadarScenes
    from datamodules.simulate import simulate_dataset

    src = Path(args.root) / args.preset
    start = time.perf_counter()
    simulate_dataset(src, preset=args.preset, seed=args.seed)
    print(f"corpus: {src} (preset {args.preset}, seed {args.seed}; ready in {time.perf_counter() - start:.1f} s)")
    names = RadarScenes(src).sequence_names()
    print(f"machine: {os.cpu_count()} CPUs; workers={args.workers}; window K=100")
    print(f"load average before: {os.getloadavg()[0]:.2f} (other processes share these CPUs)")
    print(f"{'sequences':>9} {'points':>11} {'seconds':>8} {'points/s':>10} {'vs 2M/s':>8} {'CPU s':>6} "
          f"{'pts/CPU-s':>10} {'peak MB':>8} {'vs 2GB':>7} windows")
    rows = []
    for fraction in sorted(args.fractions):
        subset = names[: max(1, math.ceil(fraction * len(names)))]
        r = measure(src, subset, args.workers)
        rate = r["points"] / r["seconds"]
        rows.append(r)
        per_cpu = r["points"] / max(r["cpu_seconds"], 1e-9)
        print(f"{len(subset):>9} {r['points']:>11,} {r['seconds']:>8.2f} {rate:>10.3g} {rate / TARGET_POINTS_PER_S:>7.2f}x "
              f"{r['cpu_seconds']:>6.1f} {per_cpu:>10.3g} {r['peak_mb']:>8.0f} {r['peak_mb'] / MEMORY_BOUND_MB:>6.2f}x "
              f"{r['splits']}")
    if len(rows) >= 2:
        n = [r["points"] for r in rows]
        t = [r["seconds"] for r in rows]
        mean_n, mean_t = sum(n) / len(n), sum(t) / len(t)
        slope = sum((a - mean_n) * (b - mean_t) for a, b in zip(n, t)) / sum((a - mean_n) ** 2 for a in n)
        intercept = mean_t - slope * mean_n
        seconds = intercept + slope * RADARSCENES_POINTS
        peaks = [r["peak_mb"] for r in rows]
        per_cpu = sum(n) / sum(r["cpu_seconds"] for r in rows)
        print(f"CPU cost: {per_cpu:.3g} points per CPU-second; on {args.workers} uncontended cores "
              f"<= {per_cpu * args.workers:.3g} points/s ({per_cpu * args.workers / TARGET_POINTS_PER_S:.2f}x target)")
        growth = (peaks[-1] - peaks[0]) / (n[-1] - n[0]) * 1e7
        print(f"fit: t = {intercept:.2f} s + N / {1 / slope:.3g} points/s (marginal rate)")
        print(f"RadarScenes size (1e8 points, extrapolated): {seconds:.0f} s, {RADARSCENES_POINTS / seconds:.3g} points/s wall "
              f"({RADARSCENES_POINTS / seconds / TARGET_POINTS_PER_S:.2f}x target)")
        print(f"peak memory: {min(peaks):.0f}..{max(peaks):.0f} MB over {n[0]:,}..{n[-1]:,} points "
              f"(growth {growth:+.0f} MB per 1e7 points; one sequence per worker in memory, so flat in corpus size)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

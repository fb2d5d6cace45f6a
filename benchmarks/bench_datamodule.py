"""DataModule throughput (windows/s as TensorDict batches, 0, 1, 2 workers) beside KalmanNet's
training consumption, measured in the same run; the loader must be >= 20x faster.

    python benchmarks/bench_datamodule.py --data study/clusters      # an existing converted dataset
    python benchmarks/bench_datamodule.py                            # simulates and converts 'default' first

Prints a table and writes JSON (default benchmarks/results/datamodule.json).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from results_io import write_json  # a sibling module: the scripts run from benchmarks/
from torch.utils.data import DataLoader

from datamodules.cluster_files import read_manifest
from datamodules.clusters import ClusterWindows, _already_batched
from estimators import KalmanNet, keys, rollout
from estimators.losses import DistanceWeightedLoss


def loader_rate(root: str, window: int, batch_size: int, workers: int, passes: int) -> tuple[float, float]:
    """Windows/s of a first pass (worker start-up included) and of the passes after it."""
    dataset = ClusterWindows(root, "train", window, batch_size, shuffle=True, shuffle_buffer=256)
    loader = DataLoader(dataset, batch_size=None, collate_fn=_already_batched, num_workers=workers,
                        persistent_workers=workers > 0)
    rates = []
    for _ in range(passes):
        windows, start = 0, time.perf_counter()
        for batch in loader:
            windows += batch.batch_size[0]
        rates.append(windows / (time.perf_counter() - start))
    return rates[0], max(rates[1:]) if len(rates) > 1 else rates[0]


def training_rate(root: str, window: int, batch_size: int, batches: int) -> float:
    """KalmanNet forward + backward + Adam step, windows/s (what training consumes)."""
    knet = KalmanNet()
    loss_fn = DistanceWeightedLoss(step_mask_key=keys.STEP_MASK)
    optimiser = torch.optim.Adam(knet.parameters(), lr=1e-3)
    data = iter(ClusterWindows(root, "train", window, batch_size))
    prepared = [next(data) for _ in range(batches)]
    start = time.perf_counter()
    for batch in prepared:
        loss = loss_fn(rollout(knet, batch).update(batch.select("target", keys.STEP_MASK)))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return batches * batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", help="converted dataset root (default: simulate + convert 'default')")
    parser.add_argument("--batch-size", type=int, default=32, help="windows per batch (default: %(default)s)")
    parser.add_argument("--passes", type=int, default=3, help="epochs over the training split per loader setting")
    parser.add_argument("--train-batches", type=int, default=4,
                        help="KalmanNet training steps timed for the consumption rate (default: %(default)s)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "datamodule.json",
                        help="where the results are written (default: benchmarks/results/datamodule.json)")
    args = parser.parse_args()
    root = args.data
    if root is None:
        from datamodules.convert import convert_dataset
        from datamodules.simulate import simulate_dataset

        tmp = Path(tempfile.mkdtemp(prefix="kb_dm_"))
        simulate_dataset(tmp / "raw", preset="default", seed=0)
        convert_dataset(tmp / "raw", tmp / "clusters")
        root = str(tmp / "clusters")
    manifest = read_manifest(root)
    window = int(manifest["parameters"]["window"])
    consumed = training_rate(root, window, args.batch_size, args.train_batches)
    rows = []
    print(f"dataset {root}: {manifest['splits']['train']['windows']} training windows of K = {window}, batch {args.batch_size}")
    print(f"KalmanNet training consumes {consumed:,.1f} windows/s")
    print(f"{'workers':>7} {'first pass':>11} {'windows/s':>10} {'x training':>11}   (later passes; workers persist)")
    for workers in (0, 1, 2):
        first, rate = loader_rate(root, window, args.batch_size, workers, args.passes)
        rows.append({"workers": workers, "first_pass_windows_per_s": first, "windows_per_s": rate,
                     "ratio_vs_training": rate / consumed})
        print(f"{workers:7d} {first:11,.0f} {rate:10,.0f} {rate / consumed:11.1f}")
    write_json(args.json, {"dataset": root, "window": window, "batch_size": args.batch_size,
                           "training_windows_per_s": consumed, "loader": rows})


if __name__ == "__main__":
    main()

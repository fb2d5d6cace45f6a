"""Two CPU processes (gloo): disjoint windows that cover the split, and the same metrics."""

import json

import pytest
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.utils.data import DataLoader

from datamodules.clusters import ClusterWindows, _already_batched
from estimators import KalmanFilter, rollout
from estimators.metrics import EstimationMetrics


def _evaluate(path, window, split, metric):
    ids = []
    kf = KalmanFilter()
    for batch in ClusterWindows(str(path), split, window, batch_size=8):
        ids += batch["meta", "window_id"][:, 0].tolist()
        metric.update(rollout(kf, batch).update(batch.select("target", "step_mask")))
    return ids


def _worker(rank, world, path, window, total, out_dir):
    dist.init_process_group("gloo", init_method=f"file://{out_dir}/rendezvous", rank=rank, world_size=world)
    metric = EstimationMetrics()
    ids = _evaluate(path, window, "validation", metric)
    result = metric.compute()  # torchmetrics all-reduces the states here
    train = ClusterWindows(str(path), "train", window, batch_size=4, shuffle=True, shuffle_buffer=16, total_windows=total)
    train_ids = [i for b in train for i in b["meta", "window_id"][:, 0].tolist()]
    (out_dir / f"rank{rank}.json").write_text(json.dumps({"ids": ids, "metrics": result, "train_ids": train_ids}))
    dist.destroy_process_group()


def test_two_ranks_are_disjoint_cover_the_split_and_agree_on_metrics(smoke_clusters, tmp_path):
    path, manifest = smoke_clusters
    window = manifest["parameters"]["window"]
    total = manifest["splits"]["train"]["windows"]
    mp.spawn(_worker, args=(2, path, window, total, tmp_path), nprocs=2, join=True)
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]

    single = EstimationMetrics()
    all_ids = _evaluate(path, window, "validation", single)
    expected = single.compute()

    a, b = (set(r["ids"]) for r in ranks)
    assert not a & b, "ranks saw the same window"
    assert a | b == set(all_ids) and len(all_ids) == manifest["splits"]["validation"]["windows"]
    for r in ranks:
        for name, value in expected.items():
            assert r["metrics"][name] == pytest.approx(value, rel=1e-9, nan_ok=True), name
    # Training: equal counts per rank (DDP needs equal steps), still disjoint.
    assert len(ranks[0]["train_ids"]) == len(ranks[1]["train_ids"]) == total // 2
    assert not set(ranks[0]["train_ids"]) & set(ranks[1]["train_ids"])


def test_loader_workers_shard_the_split(smoke_clusters):
    path, manifest = smoke_clusters
    dataset = ClusterWindows(str(path), "validation", manifest["parameters"]["window"], batch_size=5)
    loader = DataLoader(dataset, batch_size=None, collate_fn=_already_batched, num_workers=2)
    ids = [i for batch in loader for i in batch["meta", "window_id"][:, 0].tolist()]
    assert len(ids) == len(set(ids)) == manifest["splits"]["validation"]["windows"]

"""Stream converted radar-cluster windows from Parquet as TensorDict batches ``[B, K]``.

The dataset (see datamodules/PARQUET_SCHEMA.md) is ``<root>/<split>/<sequence>.parquet``
plus ``<root>/manifest.json``; ``root`` is a local path or any URI pyarrow's filesystems
understand (``s3://``, ``gs://``, ``hdfs://``; other fsspec protocols when fsspec is
installed). Windows are sharded round-robin over DDP ranks and DataLoader workers inside
``__iter__``, so the shards are disjoint and together cover the split; training adds a
shuffle buffer and gives every rank the same number of windows (DDP needs equal steps).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import lightning as L
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
import torch.distributed as dist
from tensordict import TensorDict
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from datamodules import schema
from datamodules.cluster_files import (FLOAT_COLUMNS, MEASUREMENT_DIMS, check_split_files, columns_for, filesystem,
                                      read_manifest, split_files)

# The recipes' data path: the only one prepare_data may fill with the synthetic default.
DEFAULT_PATH = "data/clusters"


def _windows_of(table: pa.Table, file: str, window: int) -> dict[str, np.ndarray]:
    """Numpy arrays ``[n_windows, K, ...]`` from a file's rows, checked for contiguity."""
    arrays = schema.as_arrays(table)
    rows = len(table)
    if rows % window:
        raise ValueError(f"{file}: {rows} rows is not a multiple of the window length K = {window}")
    n = rows // window
    out = {name: a.reshape((n, window) + a.shape[1:]) for name, a in arrays.items()}
    if n and not ((out["window_id"] == out["window_id"][:, :1]).all() and (out["step"] == np.arange(window)).all()):
        raise ValueError(f"{file}: field 'window_id'/'step': a window's K steps must be contiguous and in step order")
    return out


def as_tensordict(columns: dict[str, np.ndarray], batch_size: tuple[int, int], dtype: torch.dtype,
                  measurement: str = "cartesian") -> TensorDict:
    """``[B, T]`` numpy arrays by Parquet column -> the schema's TensorDict (floats in ``dtype``,
    small integers widened to int64), with the ``measurement`` form's columns as the measurement."""
    fields = {}
    for name, (key, shape) in columns_for(measurement).items():
        array = columns[name].reshape(tuple(batch_size) + shape)
        if measurement == "cartesian" and name == "sensor_pose":
            array = np.broadcast_to(array[..., :1, :], array.shape)  # the scan's radar for every point, the mean's too
        tensor = torch.from_numpy(np.ascontiguousarray(array))
        if name in FLOAT_COLUMNS:
            tensor = tensor.to(dtype)
        elif tensor.dtype in (torch.int8, torch.int16, torch.int32):
            tensor = tensor.to(torch.int64)
        fields[key] = tensor
    return TensorDict(fields, batch_size=list(batch_size))


def check_count(name: str, value, minimum: int, what: str) -> int:
    """``value`` if it is an integer >= ``minimum``, else a ValueError naming the argument."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: {value!r}, expected an integer >= {minimum} ({what})")
    return int(value)


def _already_batched(batch: TensorDict) -> TensorDict:
    """DataLoader collate for datasets that yield whole batches (the default would unpack them)."""
    return batch


class ClusterWindows(IterableDataset):
    """Batches of windows of one split, sharded by DDP rank and DataLoader worker.

    Args:
        root: the converted dataset (local path or URI).
        split: ``train``, ``validation``, ``test``, ``eight`` or ``follow``.
        window: K, from the manifest.
        batch_size: windows per batch.
        shuffle: shuffle file order (per epoch) and windows (buffer); training only.
        shuffle_buffer: windows held for shuffling.
        seed: base seed; the epoch is added (:meth:`set_epoch`).
        total_windows: if given (training), every shard yields ``total_windows // shards``
            windows, so all DDP ranks take the same number of steps (DDP needs that);
            otherwise every window of the split exactly once over all shards.
        dtype: floating dtype of the batches.
        n_windows: the split's window count (the manifest knows it): gives the dataset a
            length, the batches this process's DataLoader yields, so progress bars know their
            total and Lightning's fractional ``limit_*_batches`` work.
        num_workers: the DataLoader's workers (each batches its own shard), for the length.
        measurement: ``cartesian`` (the (x, y, vx, vy) pre-fit) or ``detections`` (the raw
            radar detections and their sensors' poses).

    Example:
        >>> ds = ClusterWindows("clusters", "validation", window=100, batch_size=8)  # doctest: +SKIP
        >>> next(iter(ds))[keys.MEASUREMENT_Z].shape                                  # doctest: +SKIP
        torch.Size([8, 100, 4, 4])
    """

    def __init__(self, root: str, split: str, window: int, batch_size: int, shuffle: bool = False,
                 shuffle_buffer: int = 1024, seed: int = 0, total_windows: int | None = None,
                 dtype: torch.dtype = torch.float32, n_windows: int | None = None, num_workers: int = 0,
                 measurement: str = "cartesian") -> None:
        super().__init__()
        check_count("window", window, 1, "K, steps per window")
        check_count("batch_size", batch_size, 1, "windows per batch")
        check_count("shuffle_buffer", shuffle_buffer, 1, "windows held for shuffling")
        check_count("num_workers", num_workers, 0, "DataLoader worker processes")
        self.columns, self.measurement = columns_for(measurement), measurement
        self.n_windows, self.num_workers = n_windows, num_workers
        self.root, self.split, self.window, self.batch_size = root, split, window, batch_size
        self.shuffle, self.shuffle_buffer, self.seed = shuffle, shuffle_buffer, seed
        self.total_windows, self.dtype = total_windows, dtype
        self.files = split_files(root, split)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        """Batches yielded in this process over all its DataLoader workers (see ``n_windows``)."""
        if self.n_windows is None and self.total_windows is None:
            raise TypeError("ClusterWindows has no length without n_windows (the split's window count)")
        rank, world = (dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized() else (0, 1)
        workers = max(self.num_workers, 1)
        n_shards = world * workers
        batches = 0
        for worker in range(workers):
            shard = rank * workers + worker
            if self.total_windows is not None:
                windows = self.total_windows // n_shards
            else:  # round-robin over all shards: shard s takes windows s, s + n, s + 2n, ...
                windows = max(0, -(-(self.n_windows - shard) // n_shards))
            batches += -(-windows // self.batch_size)
        return batches

    @staticmethod
    def shard() -> tuple[int, int, int, int]:
        """``(rank, world_size, worker_id, num_workers)`` of the calling process."""
        rank, world = (dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized() else (0, 1)
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        return rank, world, worker, workers

    def _my_windows(self, shard_id: int, n_shards: int) -> Iterator[tuple[dict, int]]:
        files = list(self.files)
        if self.shuffle:  # the same permutation on every shard keeps the round-robin disjoint
            np.random.default_rng([self.seed, self.epoch]).shuffle(files)
        fs, _ = filesystem(self.root)
        counter = 0
        for file in files:
            with fs.open_input_file(file) as f:
                table = pq.read_table(f, columns=list(self.columns))
            arrays = _windows_of(table, file, self.window)
            n = len(arrays["window_id"])
            first = (shard_id - counter) % n_shards
            for index in range(first, n, n_shards):
                yield arrays, index
            counter += n

    def _shuffled(self, windows: Iterator, rng: np.random.Generator) -> Iterator:
        buffer = []
        for item in windows:
            if len(buffer) < self.shuffle_buffer:
                buffer.append(item)
                continue
            slot = rng.integers(len(buffer))
            yield buffer[slot]
            buffer[slot] = item
        rng.shuffle(buffer)
        yield from buffer

    def __iter__(self) -> Iterator[TensorDict]:
        rank, world, worker, workers = self.shard()
        n_shards, shard_id = world * workers, rank * workers + worker
        quota = None if self.total_windows is None else self.total_windows // n_shards
        windows = self._my_windows(shard_id, n_shards)
        if self.shuffle:
            windows = self._shuffled(windows, np.random.default_rng([self.seed, self.epoch, shard_id]))
        batch, delivered = [], 0
        for item in windows:
            if quota is not None and delivered >= quota:
                break
            batch.append(item)
            delivered += 1
            if len(batch) == self.batch_size:
                yield self.collate(batch)
                batch = []
        if batch:
            yield self.collate(batch)

    def collate(self, items: Sequence[tuple[dict, int]]) -> TensorDict:
        """Stack windows into a ``[B, K]`` TensorDict with the schema's keys."""
        columns = {name: np.stack([arrays[name][index] for arrays, index in items]) for name in self.columns}
        return as_tensordict(columns, (len(items), self.window), self.dtype, self.measurement)


class RadarClusterDataModule(L.LightningDataModule):
    """Radar-cluster windows for fit, validate, test and predict.

    ``prepare_data`` simulates (preset ``preset``) and converts the embedded synthetic
    default when ``path`` is the default path (:data:`DEFAULT_PATH`, the recipes' own),
    holds no dataset yet and ``generate`` is true, and says so. Any other path without a
    dataset is an error naming it: a mistyped path never silently becomes a simulation.

    Args:
        path: converted dataset root (local path or URI).
        batch_size: windows per batch.
        num_workers: DataLoader worker processes.
        shuffle_buffer: windows held for shuffling the training split.
        seed: data-order seed (and simulation seed when generating).
        generate: simulate and convert the synthetic default at :data:`DEFAULT_PATH` when it
            has no dataset.
        preset: simulation preset for generation (``smoke``, ``default``, ``paper``).
        raw_path: where generation writes the RadarScenes layout (default ``<path>-raw``).
        convert_workers: processes for the conversion.
        train_split: the split ``fit`` trains on.
        val_split: the split ``fit`` validates on each epoch, and ``validate`` evaluates.
        test_splits: the splits ``test`` evaluates, one dataloader each (default the held-out ``test``, ``eight``, ``follow``).
        predict_split: the split ``predict`` writes estimates for.
        pin_memory: pin batches for fast host-to-GPU copies.
        precision: ``float32`` or ``float64`` batches.
        measurement: what the batches' measurement is: ``cartesian``, the converter's
            ``(x, y, vx, vy)`` pre-fit (for estimators with the default measurement model), or
            ``detections``, the selected raw detections (range, azimuth, compensated Doppler,
            with ``("measurement", "sensor_pose")``; for estimators built with
            :class:`~estimators.measurements.RadarDetection`). Both come from one conversion.

    Example:
        >>> dm = RadarClusterDataModule("clusters", preset="smoke")  # doctest: +SKIP
        >>> dm.prepare_data(); dm.setup("fit")                       # doctest: +SKIP
    """

    def __init__(
        self,
        path: str = "data/clusters",  # DEFAULT_PATH
        batch_size: int = 32,
        num_workers: int = 0,
        shuffle_buffer: int = 1024,
        seed: int = 0,
        generate: bool = True,
        preset: str = "default",
        raw_path: str | None = None,
        convert_workers: int = 1,
        train_split: str = "train",
        val_split: str = "validation",
        test_splits: list[str] | None = None,
        predict_split: str = "validation",
        pin_memory: bool = True,
        precision: str = "float32",
        measurement: str = "cartesian",
    ) -> None:
        super().__init__()
        columns_for(measurement)  # a clear error for an unknown form
        self.measurement = measurement
        if precision not in ("float32", "float64"):
            raise ValueError(f"precision: {precision!r}, expected 'float32' or 'float64'")
        check_count("batch_size", batch_size, 1, "windows per batch")
        check_count("num_workers", num_workers, 0, "DataLoader worker processes; 0 loads in the main process")
        check_count("shuffle_buffer", shuffle_buffer, 1, "windows held for shuffling the training split")
        check_count("convert_workers", convert_workers, 1, "processes for the conversion")
        for name, split in (("train_split", train_split), ("val_split", val_split), ("predict_split", predict_split)):
            if not isinstance(split, str) or not split:
                raise ValueError(f"{name}: {split!r}, expected a split name such as 'train' or 'validation'")
        if test_splits is not None and (isinstance(test_splits, str) or not all(isinstance(s, str) and s for s in test_splits)):
            raise ValueError(f"test_splits: {test_splits!r}, expected a list of split names such as ['test', 'eight']")
        self.path, self.batch_size, self.num_workers = str(path), batch_size, num_workers
        self.shuffle_buffer, self.seed, self.generate, self.preset = shuffle_buffer, seed, generate, preset
        self.raw_path = raw_path or f"{str(path).rstrip('/')}-raw"
        self.convert_workers = convert_workers
        self.train_split, self.val_split, self.predict_split = train_split, val_split, predict_split
        self.test_splits = list(test_splits) if test_splits is not None else ["test", "eight", "follow"]
        self.pin_memory, self.dtype = pin_memory, getattr(torch, precision)
        self.manifest: dict | None = None

    def prepare_data(self) -> None:
        try:
            read_manifest(self.path)
            return
        except FileNotFoundError:
            if not (self.generate and Path(self.path) == Path(DEFAULT_PATH)):
                why = ("generation is disabled (data.generate=false)" if not self.generate else
                       f"only the default path {DEFAULT_PATH!r} is generated")
                raise FileNotFoundError(
                    f"data path {self.path!r} holds no converted dataset (no manifest.json); {why}. Point data.path "
                    "at a dataset made by `kalmanbench data convert SRC DST`, or make one with `kalmanbench data "
                    "simulate RAW` first") from None
        from datamodules.convert import convert_dataset
        from datamodules.simulate import simulate_dataset

        raw = Path(self.raw_path)
        if not ((raw / "sequences.json").is_file() or (raw / "data" / "sequences.json").is_file()):
            print(f"kalmanbench: no dataset at {self.path}: simulating the synthetic '{self.preset}' corpus "
                  f"(seed {self.seed}) into {raw}", file=sys.stderr, flush=True)
            simulate_dataset(raw, preset=self.preset, seed=self.seed)
        print(f"kalmanbench: converting {raw} into {self.path}", file=sys.stderr, flush=True)
        convert_dataset(raw, self.path, workers=self.convert_workers)

    def setup(self, stage: str | None = None) -> None:
        self.manifest = read_manifest(self.path)
        if self.manifest.get("schema_version") != schema.SCHEMA_VERSION:
            raise ValueError(f"{self.path}/manifest.json: field 'schema_version' is {self.manifest.get('schema_version')}, "
                             f"expected {schema.SCHEMA_VERSION}; reconvert the dataset")
        self.window = int(self.manifest["parameters"]["window"])
        needed = {"fit": [self.train_split, self.val_split], "validate": [self.val_split], "test": self.test_splits,
                  "predict": [self.predict_split]}.get(stage, [self.train_split, self.val_split, *self.test_splits])
        for split in needed:
            if split not in self.manifest.get("splits", {}):
                raise FileNotFoundError(f"{self.path}/{split}: split {split!r} is not in this dataset; "
                                        f"the dataset has {sorted(self.manifest.get('splits', {}))}")
            check_split_files(self.path, self.manifest, split)

    @property
    def measurement_dim(self) -> int:
        return MEASUREMENT_DIMS[self.measurement]

    @property
    def state_dim(self) -> int:
        return schema.STATE_DIM

    def set_epoch(self, epoch: int) -> None:
        loader = getattr(self, "_train_loader", None)
        if loader is not None:
            loader.dataset.set_epoch(epoch)

    def _loader(self, split: str, train: bool) -> DataLoader:
        total = self.manifest["splits"][split]["windows"] if train else None
        dataset = ClusterWindows(self.path, split, self.window, self.batch_size, shuffle=train,
                                 shuffle_buffer=self.shuffle_buffer, seed=self.seed, total_windows=total, dtype=self.dtype,
                                 n_windows=self.manifest["splits"][split]["windows"], num_workers=self.num_workers,
                                 measurement=self.measurement)
        return DataLoader(dataset, batch_size=None, collate_fn=_already_batched, num_workers=self.num_workers,
                          pin_memory=self.pin_memory and torch.cuda.is_available(),
                          persistent_workers=False)

    def train_dataloader(self) -> DataLoader:
        self._train_loader = self._loader(self.train_split, train=True)
        return self._train_loader

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_split, train=False)

    def test_dataloader(self) -> list[DataLoader]:
        return [self._loader(split, train=False) for split in self.test_splits]

    def predict_dataloader(self) -> DataLoader:
        return self._loader(self.predict_split, train=False)


def continuous_tracks(root: str, split: str, dtype: torch.dtype = torch.float32, gap_dt: float = 0.05,
                      measurement: str = "cartesian") -> TensorDict:
    """Every track of a split as one continuous sequence: its windows joined end to end.

    The paper evaluates its drives as one continuous track each, while the converted windows
    restart the filter every K steps. This joins a track's windows (in time order) into one
    ``[n_tracks, T_max]`` sequence that starts once (``is_init`` at its first step only), with
    ``dt`` from the timestamps across window boundaries. Shorter tracks are padded at the end
    with ``step_mask`` false (no points, ``dt = gap_dt``: pure predictions nothing counts).
    ``measurement`` as in :class:`RadarClusterDataModule`.

    Example:
        >>> tracks = continuous_tracks("clusters", "eight")  # doctest: +SKIP
        >>> tracks.batch_size                                 # doctest: +SKIP
        torch.Size([1, 1900])
    """
    return joined_continuous_tracks([(root, split)], dtype, gap_dt, measurement)[0]


def joined_continuous_tracks(sources: Sequence[tuple[str, str]], dtype: torch.dtype = torch.float32, gap_dt: float = 0.05,
                             measurement: str = "cartesian") -> tuple[TensorDict, np.ndarray]:
    """The continuous tracks (:func:`continuous_tracks`) of several ``(root, split)`` sources in
    one ``[n_tracks, T_max]`` batch, so that a step-by-step estimator rolls them all out in one
    pass: returns ``(tracks, source)``, ``source[i]`` the index in ``sources`` of row ``i``.
    Rows are ordered by source, then as :func:`continuous_tracks` orders them.

    Example:
        >>> tracks, source = joined_continuous_tracks([("a", "eight"), ("b", "eight")])  # doctest: +SKIP
        >>> source                                                                       # doctest: +SKIP
        array([0, 1])
    """
    wanted = columns_for(measurement)
    parts = []
    for number, (root, split) in enumerate(sources):
        fs, _ = filesystem(root)
        files = split_files(root, split)
        if not files:
            raise FileNotFoundError(f"{root}/{split}: split {split!r} has no Parquet files")
        for file in files:
            with fs.open_input_file(file) as f:
                table = pq.read_table(f, columns=[*wanted, "sequence", "track_id"])
            arrays = schema.as_arrays(table)
            track = np.char.add(np.asarray(arrays.pop("sequence"), dtype=str), np.char.add("/", np.asarray(arrays.pop("track_id"), dtype=str)))
            real = arrays["step_mask"]
            parts.append(({k: v[real] for k, v in arrays.items()}, track[real], number))
    arrays = {k: np.concatenate([p[0][k] for p in parts]) for k in parts[0][0]}
    track = np.concatenate([p[1] for p in parts])
    owner = np.concatenate([np.full(len(p[1]), p[2]) for p in parts])
    # (source, track name) -> one row; np.unique sorts the pairs by source first.
    _, first, index = np.unique(np.rec.fromarrays([owner, track]), return_index=True, return_inverse=True)
    index = index.reshape(-1)
    order = np.lexsort((arrays["timestamp"], index))
    arrays, index = {k: v[order] for k, v in arrays.items()}, index[order]
    lengths = np.bincount(index, minlength=len(first))
    position = np.arange(len(index)) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    n, steps = len(first), int(lengths.max())
    columns = {}
    for name in wanted:
        value = arrays[name]
        out = np.empty((n, steps) + value.shape[1:], dtype=value.dtype)
        out[...] = np.eye(value.shape[-1]) if name in ("R", "detection_R") else 0
        out[index, position] = value
        columns[name] = out
    dt = np.full((n, steps), gap_dt)
    gaps = np.diff(columns["timestamp"], axis=1) * 1e-6
    dt[:, 1:] = np.where(np.arange(1, steps)[None, :] < lengths[:, None], gaps, gap_dt)
    dt[:, 0] = 0.0
    columns["dt"] = dt
    columns["is_init"] = np.broadcast_to(np.arange(steps)[None, :] == 0, (n, steps)).copy()  # writable for torch
    return as_tensordict(columns, (n, steps), dtype, measurement), owner[first]

"""``kalmanbench predict`` output: the estimates as Parquet, one row per window-step.

``predictions-rank<r>.parquet`` under ``output_dir``, one file per process; the columns, the
provenance in the file's metadata and how to join it with the dataset are in
``datamodules/PREDICTIONS_SCHEMA.md``. Files are written under a temporary name
(``.predictions-rank<r>.parquet.tmp-<pid>``) and renamed when the epoch ends, so a file that
exists is complete; a run deletes the temporaries that killed runs left there (those whose
process is gone, see :func:`datamodules.files.remove_stale_temporaries`).
"""

from __future__ import annotations

import os
from pathlib import Path

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lightning.pytorch.callbacks import BasePredictionWriter

from datamodules import files
from estimators import config, keys

IDENTITY = ("split", "sequence", "track_id")  # looked up in the dataset by window_id

COLUMNS = {
    "prior_state": keys.PRIOR_STATE,
    "prior_covariance": keys.PRIOR_COVARIANCE,
    "posterior_state": keys.POSTERIOR_STATE,
    "posterior_covariance": keys.POSTERIOR_COVARIANCE,
    "covariance_known": keys.POSTERIOR_COVARIANCE_KNOWN,
    "innovation_mask": keys.INNOVATION_MASK,
    "mode_probabilities": keys.IMM_PROBABILITIES,
}


def _fixed_list(values: np.ndarray) -> pa.Array:
    flat = values.reshape(len(values), -1)
    dtype = np.float32 if flat.dtype.kind == "f" else flat.dtype
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.astype(dtype).reshape(-1)), flat.shape[1])


def predictions_table(out) -> pa.Table:
    """A predict batch (``[B, K]`` tensordict) as rows of the schema above."""
    rows = out.batch_size.numel()

    def column(key, dtype=None):
        value = out.get(key).reshape(rows, *out.get(key).shape[2:]).numpy()
        return value if dtype is None else value.astype(dtype)

    data = {
        "window_id": pa.array(column(("meta", "window_id"), np.int64)),
        "step": pa.array(column(("meta", "step"), np.int32)),
        "timestamp": pa.array(column(("meta", "timestamp"), np.int64)),
        "step_mask": pa.array(column(keys.STEP_MASK, bool)),
    }
    for name, key in COLUMNS.items():
        if out.get(key, None) is not None:
            data[name] = _fixed_list(column(key))
    return pa.table(data)


def window_identity(datamodule) -> dict[str, np.ndarray]:
    """``window_id`` (sorted) -> split, sequence and track_id of every window of the predict split."""
    from datamodules.cluster_files import split_files

    tables = [pq.read_table(f, columns=["window_id", "step", *IDENTITY], filters=[("step", "=", 0)])
              for f in split_files(datamodule.path, datamodule.predict_split)]
    table = pa.concat_tables(tables).sort_by("window_id")
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in ("window_id", *IDENTITY)}


def provenance(trainer, task) -> dict:
    """What made these estimates: the estimator (class and configuration), the checkpoint, the data."""
    from recipes.study import manifest_hash

    datamodule = trainer.datamodule
    estimator = task.estimator
    return {
        "estimator_class": f"{type(estimator).__module__}.{type(estimator).__qualname__}",
        "estimator": repr(estimator),
        "estimator_config": config.to_config(estimator),  # class_path/init_args: estimators.config.from_config builds it
        "task": {k: v for k, v in dict(task.hparams).items() if isinstance(v, (str, int, float, bool, list, type(None)))},
        "checkpoint": str(trainer.ckpt_path) if trainer.ckpt_path else None,
        "data_path": str(datamodule.path),
        "split": datamodule.predict_split,
        "manifest_sha256": manifest_hash(datamodule.manifest),
    }


class ParquetPredictionWriter(BasePredictionWriter):
    """Write ``predict`` outputs to ``output_dir/predictions-rank<r>.parquet``, streaming.

    Args:
        output_dir: folder for the files (created).

    Example:
        >>> writer = ParquetPredictionWriter("predictions")  # trainer.callbacks in a recipe
    """

    def __init__(self, output_dir: str = "predictions") -> None:
        super().__init__(write_interval="batch")
        self.output_dir = Path(output_dir)
        self._writer: pq.ParquetWriter | None = None
        self._tmp: Path | None = None

    def _final(self, trainer) -> Path:
        return self.output_dir / f"predictions-rank{trainer.global_rank}.parquet"

    def on_predict_start(self, trainer, pl_module) -> None:
        """Create the folder and delete stale temporaries: those of dead processes, of this
        rank's file (of every rank's when this run is one process: no other rank of it runs)."""
        files.make_output_dir(self.output_dir, "predictions folder")
        mine = self._final(trainer).name if trainer.world_size > 1 else "predictions-rank*.parquet"
        files.remove_stale_temporaries(self.output_dir, f".{mine}{files.TEMPORARY_MARK}*")

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx):
        table = predictions_table(prediction)
        if self._writer is None:
            self._identity = window_identity(trainer.datamodule)
            table = self._with_identity(table)
            files.make_output_dir(self.output_dir, "predictions folder")
            self._tmp = files.temporary_path(self._final(trainer))
            schema = table.schema.with_metadata({b"kalmanbench.provenance": json.dumps(provenance(trainer, pl_module)).encode()})
            self._writer = pq.ParquetWriter(self._tmp, schema)
        else:
            table = self._with_identity(table)
        self._writer.write_table(table)

    def _with_identity(self, table: pa.Table) -> pa.Table:
        """The window's split, sequence and track_id beside window_id and step (first columns)."""
        ids = table.column("window_id").to_numpy()
        index = np.searchsorted(self._identity["window_id"], ids)
        for position, name in enumerate(IDENTITY):
            table = table.add_column(position, name, pa.array(self._identity[name][index], type=pa.string()))
        return table

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        if self._writer is not None:
            self._writer.close()
            os.replace(self._tmp, self._final(trainer))
            self._writer, self._tmp = None, None

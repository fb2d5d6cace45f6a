"""``kalmanbench predict`` output: the estimates as Parquet, one row per window-step.

Schema (``predictions-rank<r>.parquet`` under ``output_dir``; one file per process):

| column | type | meaning |
| --- | --- | --- |
| window_id | int64 | the input window (joins with the cluster dataset's window_id) |
| step | int32 | step within the window |
| timestamp | int64 | µs, the scan's timestamp |
| step_mask | bool | false at a padded step |
| prior_state | fixed_size_list<float32, 6> | x⁻ (x, y, vx, vy, ax, ay) |
| prior_covariance | fixed_size_list<float32, 36> | P⁻ row-major |
| posterior_state | fixed_size_list<float32, 6> | x⁺ |
| posterior_covariance | fixed_size_list<float32, 36> | P⁺ row-major (NaN where unknown) |
| covariance_known | fixed_size_list<bool, 36> | which entries of P⁺ the estimator knows |
| innovation_mask | fixed_size_list<bool, P> | which of the step's points updated the state |
| mode_probabilities | fixed_size_list<float32, r> | IMM only: μ after the step |

Files are written under a temporary name and renamed when the epoch ends, so a file
that exists is complete.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lightning.pytorch.callbacks import BasePredictionWriter

from estimators import keys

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

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx):
        table = predictions_table(prediction)
        if self._writer is None:
            self.output_dir.mkdir(parents=True, exist_ok=True)
            self._tmp = self.output_dir / f".{self._final(trainer).name}.tmp-{os.getpid()}"
            self._writer = pq.ParquetWriter(self._tmp, table.schema)
        self._writer.write_table(table)

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        if self._writer is not None:
            self._writer.close()
            os.replace(self._tmp, self._final(trainer))
            self._writer, self._tmp = None, None

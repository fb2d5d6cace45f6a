"""The Parquet schema of converted radar clusters (see datamodules/PARQUET_SCHEMA.md).

One row per window-step; a window's K steps are contiguous and in step order. Files
are ``<dst>/<split>/<sequence>.parquet``.

Example:
    >>> SCHEMA.field("z").type
    FixedSizeListType(fixed_size_list<item: float>[16])
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datamodules.layout import SEQUENCE_CATEGORIES
from datamodules.selection import MAX_POINTS

SCHEMA_VERSION = 2  # 2: the raw detections (detection_z, detection_R, detection_mask, sensor_pose)
STATE_DIM = 6
MEASUREMENT_DIM = 4
DETECTION_DIM = 3  # range, azimuth, compensated Doppler (estimators.measurements.RadarDetection)
SENSOR_POSE_DIM = 3  # x, y, yaw of the detecting radar in the tracking frame
SPLITS = SEQUENCE_CATEGORIES  # a split per known sequences.json category, named after it

TARGET_NONE, TARGET_GROUND_TRUTH, TARGET_CENTROID = 0, 1, 2


def _fsl(item, size):
    return pa.list_(item, size)


SCHEMA = pa.schema([
    ("window_id", pa.int64()),
    ("split", pa.string()),
    ("sequence", pa.string()),
    ("track_id", pa.string()),
    ("step", pa.int32()),
    ("timestamp", pa.int64()),
    ("dt", pa.float32()),
    ("is_init", pa.bool_()),
    ("step_mask", pa.bool_()),
    ("n_points", pa.int8()),
    ("cluster_size", pa.int16()),
    ("z", _fsl(pa.float32(), MAX_POINTS * MEASUREMENT_DIM)),
    ("R", _fsl(pa.float32(), MAX_POINTS * MEASUREMENT_DIM * MEASUREMENT_DIM)),
    ("point_mask", _fsl(pa.bool_(), MAX_POINTS)),
    ("detection_z", _fsl(pa.float32(), MAX_POINTS * DETECTION_DIM)),
    ("detection_R", _fsl(pa.float32(), MAX_POINTS * DETECTION_DIM * DETECTION_DIM)),
    ("detection_mask", _fsl(pa.bool_(), MAX_POINTS)),
    ("sensor_pose", _fsl(pa.float32(), MAX_POINTS * SENSOR_POSE_DIM)),
    ("target_state", _fsl(pa.float32(), STATE_DIM)),
    ("target_mask", _fsl(pa.bool_(), STATE_DIM)),
    ("target_range", pa.float32()),
    ("target_source", pa.int8()),
    ("manoeuvre", pa.int8()),
    ("velocity_rank", pa.int8()),
    ("sensor_id", pa.int8()),
    ("label_id", pa.int8()),
    ("ego_x", pa.float64()),
    ("ego_y", pa.float64()),
    ("ego_yaw", pa.float32()),
    ("ego_speed", pa.float32()),
    ("ego_yaw_rate", pa.float32()),
])


def build_table(columns: dict, metadata: dict[bytes, bytes] | None = None) -> pa.Table:
    """A table in :data:`SCHEMA` from numpy columns; list columns given as 2-D arrays."""
    arrays = []
    n = None
    for field in SCHEMA:
        value = columns[field.name]
        if pa.types.is_fixed_size_list(field.type):
            flat = np.ascontiguousarray(value).reshape(-1)
            size = field.type.list_size
            array = pa.FixedSizeListArray.from_arrays(pa.array(flat, type=field.type.value_type), size)
        elif pa.types.is_string(field.type):
            array = pa.array(value, type=field.type) if not isinstance(value, pa.Array) else value
        else:
            array = pa.array(np.asarray(value), type=field.type)
        if n is None:
            n = len(array)
        elif len(array) != n:
            raise ValueError(f"column {field.name!r} has {len(array)} rows, expected {n}")
        arrays.append(array)
    return pa.Table.from_arrays(arrays, schema=SCHEMA.with_metadata(metadata or {}))


def split_files(dst, split: str) -> list[Path]:
    """The finished Parquet files of one split, in name order."""
    return sorted(Path(dst, split).glob("*.parquet"))


def read_split(dst, split: str, columns=None) -> pa.Table:
    """Read one split of a converted dataset into one table (rows in file order).

    Example:
        >>> table = read_split("clusters", "train")  # doctest: +SKIP
    """
    files = split_files(dst, split)
    if not files:
        return SCHEMA.empty_table() if columns is None else SCHEMA.empty_table().select(columns)
    tables = [pq.read_table(f, columns=columns) for f in files]
    return pa.concat_tables([t.replace_schema_metadata(None) for t in tables])


def as_arrays(table: pa.Table) -> dict[str, np.ndarray]:
    """Numpy views of a table, list columns reshaped to ``[rows, P, 4]``, ``[rows, P, 4, 4]`` ...

    Example:
        >>> arrays = as_arrays(read_split("clusters", "train"))  # doctest: +SKIP
        >>> arrays["R"].shape                                     # doctest: +SKIP
        (500300, 4, 4, 4)
    """
    shapes = {"z": (MAX_POINTS, MEASUREMENT_DIM), "R": (MAX_POINTS, MEASUREMENT_DIM, MEASUREMENT_DIM),
              "point_mask": (MAX_POINTS,), "target_state": (STATE_DIM,), "target_mask": (STATE_DIM,),
              "detection_z": (MAX_POINTS, DETECTION_DIM), "detection_R": (MAX_POINTS, DETECTION_DIM, DETECTION_DIM),
              "detection_mask": (MAX_POINTS,), "sensor_pose": (MAX_POINTS, SENSOR_POSE_DIM)}
    out = {}
    for name in table.column_names:
        column = table.column(name).combine_chunks()
        if name in shapes:
            values = column.flatten().to_numpy(zero_copy_only=False)
            out[name] = values.reshape((len(column),) + shapes[name])
        else:
            out[name] = column.to_numpy(zero_copy_only=False)
    return out

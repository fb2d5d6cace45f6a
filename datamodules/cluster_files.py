"""The converted dataset's files: where they are (a local path or a URI), the columns a batch
is read from by measurement form, and the checks of the files against the manifest.

Example:
    >>> sorted(columns_for("detections"))[:3]
    ['detection_R', 'detection_mask', 'detection_z']
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from datamodules import schema
from estimators import keys


# Parquet column -> (schema key, trailing shape per step), for each form of the measurement:
# "cartesian", the converter's (x, y, vx, vy) pre-fit (estimators.measurements.PositionVelocity),
# or "detections", the selected raw radar detections (RadarDetection).
MEASUREMENT_COLUMNS = {
    "cartesian": {
        "z": (keys.MEASUREMENT_Z, (schema.MAX_POINTS, schema.MEASUREMENT_DIM)),
        "R": (keys.MEASUREMENT_R, (schema.MAX_POINTS, schema.MEASUREMENT_DIM, schema.MEASUREMENT_DIM)),
        "point_mask": (keys.MEASUREMENT_MASK, (schema.MAX_POINTS,)),
        "velocity_rank": (keys.MEASUREMENT_VELOCITY_RANK, ()),
        # The detecting radar's pose, for models of where on the object the point lies
        # (VisibleFace): a step is one radar's scan, so every point has its first detection's.
        "sensor_pose": (keys.MEASUREMENT_SENSOR_POSE, (schema.MAX_POINTS, schema.SENSOR_POSE_DIM)),
    },
    "detections": {
        "detection_z": (keys.MEASUREMENT_Z, (schema.MAX_POINTS, schema.DETECTION_DIM)),
        "detection_R": (keys.MEASUREMENT_R, (schema.MAX_POINTS, schema.DETECTION_DIM, schema.DETECTION_DIM)),
        "detection_mask": (keys.MEASUREMENT_MASK, (schema.MAX_POINTS,)),
        "sensor_pose": (keys.MEASUREMENT_SENSOR_POSE, (schema.MAX_POINTS, schema.SENSOR_POSE_DIM)),
    },
}
MEASUREMENT_DIMS = {"cartesian": schema.MEASUREMENT_DIM, "detections": schema.DETECTION_DIM}
COMMON_COLUMNS = {
    "dt": (keys.DT, ()),
    "is_init": (keys.IS_INIT, (1,)),
    "step_mask": (keys.STEP_MASK, ()),
    "target_state": (keys.TARGET_STATE, (schema.STATE_DIM,)),
    "target_mask": (keys.TARGET_MASK, (schema.STATE_DIM,)),
    "target_range": (keys.TARGET_RANGE, ()),
    "window_id": (("meta", "window_id"), ()),
    "timestamp": (("meta", "timestamp"), ()),
    "step": (("meta", "step"), ()),
    "manoeuvre": (("meta", "manoeuvre"), ()),
    "sensor_id": (("meta", "sensor_id"), ()),
}


def columns_for(measurement: str = "cartesian") -> dict:
    """Parquet column -> (schema key, trailing shape) of the batches for ``measurement``."""
    if measurement not in MEASUREMENT_COLUMNS:
        raise ValueError(f"measurement: {measurement!r}, expected one of {sorted(MEASUREMENT_COLUMNS)}")
    return {**MEASUREMENT_COLUMNS[measurement], **COMMON_COLUMNS}


COLUMNS = columns_for("cartesian")
FLOAT_COLUMNS = ("z", "R", "detection_z", "detection_R", "sensor_pose", "dt", "target_state", "target_range")


def filesystem(root: str) -> tuple[pafs.FileSystem, str]:
    """The pyarrow filesystem and path for a local path or a URI."""
    if "://" not in str(root):
        return pafs.LocalFileSystem(), os.path.abspath(root)
    try:
        return pafs.FileSystem.from_uri(str(root))
    except pa.ArrowInvalid:
        import fsspec  # an fsspec-only protocol

        fs, path = fsspec.core.url_to_fs(str(root))
        return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path


def read_manifest(root: str) -> dict:
    fs, path = filesystem(root)
    manifest = f"{path}/manifest.json"
    if fs.get_file_info(manifest).type != pafs.FileType.File:
        raise FileNotFoundError(f"{root}: no converted dataset here (missing manifest.json); "
                                "run `kalmanbench data convert SRC DST` or enable generation")
    with fs.open_input_stream(manifest) as f:
        text = f.read().decode(errors="replace")
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{manifest}: not valid JSON ({err}); reconvert the dataset") from None


def split_files(root: str, split: str) -> list[str]:
    """The split's Parquet files in name order (their names do not start with a dot)."""
    fs, path = filesystem(root)
    info = fs.get_file_info(pafs.FileSelector(f"{path}/{split}", allow_not_found=True))
    names = [i.path for i in info if i.type == pafs.FileType.File and i.path.endswith(".parquet")]
    return sorted(n for n in names if not Path(n).name.startswith("."))


def check_file_schema(root: str, file: str) -> None:
    """Raise ValueError naming the file and field if a Parquet file does not match the schema."""
    fs, _ = filesystem(root)
    try:
        with fs.open_input_file(file) as f:
            found = pq.read_schema(f)
    except (pa.ArrowInvalid, OSError) as err:
        raise ValueError(f"{file}: not a readable Parquet file ({err}); reconvert the dataset") from None
    for name in {**COLUMNS, **MEASUREMENT_COLUMNS["detections"]}:
        expected = schema.SCHEMA.field(name).type
        if name not in found.names:
            raise ValueError(f"{file}: field {name!r} missing; expected {expected} (schema version {schema.SCHEMA_VERSION})")
        if found.field(name).type != expected:
            raise ValueError(f"{file}: field {name!r} is {found.field(name).type}, expected {expected}")


def check_split_files(root: str, manifest: dict, split: str) -> list[str]:
    """The split's files, checked against the manifest: the same sequences, each file's schema,
    and each file's window count. Raises ValueError naming the file and what was expected, so a
    deleted, foreign or truncated file never silently changes what is trained or evaluated on."""
    fs, path = filesystem(root)
    files = split_files(root, split)
    expected = {f"{name}.parquet" for name in manifest["splits"].get(split, {}).get("sequences", [])}
    found = {Path(f).name for f in files}
    if found != expected:
        missing, extra = sorted(expected - found), sorted(found - expected)
        raise ValueError(f"{root}/{split}: the files do not match manifest.json"
                         + (f"; missing {missing}" if missing else "") + (f"; not in the manifest {extra}" if extra else "")
                         + "; reconvert the dataset (kalmanbench data convert) or restore the files")
    windows = {s["sequence"]: s["windows"] for s in manifest.get("sequences", []) if s.get("split") == split}
    window = int(manifest["parameters"]["window"])
    for file in files:
        check_file_schema(root, file)
        with fs.open_input_file(file) as f:
            rows = pq.read_metadata(f).num_rows
        want = windows.get(Path(file).stem)
        if want is not None and rows != want * window:
            raise ValueError(f"{file}: {rows} rows, but manifest.json says {want} windows of K = {window} "
                             f"({want * window} rows); reconvert the dataset")
    return files

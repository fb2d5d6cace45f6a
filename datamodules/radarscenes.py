"""Reader for the official RadarScenes layout (h5py + json), validating as it reads.

The dataset root is the folder holding ``sequences.json`` (the official download has it
in ``RadarScenes/data/``; passing ``RadarScenes/`` also works). Sequences live in
``<root>/<sequence>/`` (or ``<root>/data/<sequence>/``) with ``radar_data.h5``,
``scenes.json`` and ``camera/``; ``sensors.json`` (or ``sensor.json``) sits next to
``sequences.json`` (absent: the official default mountings, as in
``radar_scenes.sensors.get_mounting``).

Every field is cast on read to a fixed dtype (timestamps int64 microseconds, sensor and
label ids int8, floats float64, ids bytes), so nothing downstream depends on the file's
integer widths or string lengths. Rows with a NaN (or another non-finite value) in any
loaded float field (the last rows of real sequences 149-157) are skipped and counted. A
sequence's category must be one of :data:`~datamodules.layout.SEQUENCE_CATEGORIES`.

Example:
    >>> from datamodules.simulate import simulate_dataset
    >>> import tempfile
    >>> root = simulate_dataset(tempfile.mkdtemp(), preset="smoke", seed=0)
    >>> dataset = RadarScenes(root)
    >>> name = dataset.sequence_names()[0]
    >>> sequence = dataset.read_sequence(name)
    >>> bool((sequence.radar["timestamp"] == sequence.scenes.timestamp[sequence.row_scene]).all())
    True
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from datamodules import layout

_FLOAT_FIELDS = tuple(name for name, kind in layout.RADAR_FIELDS if kind == "f")
_CANONICAL = {"i": np.int64, "f": np.float64}
_SMALL_INTS = {"sensor_id": np.int8, "label_id": np.int8}


class RadarScenesFormatError(ValueError):
    """A RadarScenes file does not have the expected content.

    The message names the file, the field and what was expected.
    """

    def __init__(self, path, field_name: str, expected: str, found: str = ""):
        self.path, self.field_name = Path(path), field_name
        detail = f"; found {found}" if found else ""
        super().__init__(f"{path}: field {field_name!r}: expected {expected}{detail}")


@dataclass
class SceneTable:
    """The scenes of one sequence in chain order (each scene = one scan of one sensor)."""

    timestamp: np.ndarray  # int64 us
    sensor_id: np.ndarray  # int8
    start: np.ndarray  # int64: radar_indices[0]
    end: np.ndarray  # int64: radar_indices[1] (exclusive)
    odometry_index: np.ndarray  # int64
    image_name: list[str]

    def __len__(self) -> int:
        return len(self.timestamp)


@dataclass
class SequenceData:
    """One sequence read and validated; radar rows with NaNs already removed.

    ``radar`` maps field name -> array over the kept rows, ``row_scene`` gives each kept
    row's scene (index into ``scenes``), ``rows_total`` counts all rows in the file and
    ``nan_rows`` those skipped; ``row_index`` is each kept row's index in the file (None:
    every row was kept, so the index is the position).
    """

    name: str
    category: str
    path: Path
    radar: dict[str, np.ndarray]
    odometry: dict[str, np.ndarray]
    scenes: SceneTable
    row_scene: np.ndarray
    rows_total: int
    nan_rows: int
    unscened_rows: int = 0  # finite rows outside every scene's radar_indices
    meta: dict = field(default_factory=dict)
    row_index: np.ndarray | None = None

    def file_row(self, position) -> int:
        """The row in radar_data.h5 of the kept row at ``position``."""
        return int(position if self.row_index is None else self.row_index[position])


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise RadarScenesFormatError(path, "<file>", "an existing JSON file", "no such file")
    try:
        with open(path, "rb") as handle:
            return json.load(handle)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise RadarScenesFormatError(path, "<file>", "valid JSON", f"{type(err).__name__}: {err}") from err


def _require(mapping: dict, key: str, path: Path, expected: str, where: str = ""):
    if not isinstance(mapping, dict) or key not in mapping:
        raise RadarScenesFormatError(path, where + key, expected, "missing")
    return mapping[key]


class RadarScenes:
    """A RadarScenes dataset on disk (the real one or the simulator's).

    Args:
        root: folder with ``sequences.json``, or its parent holding ``data/``.
        ground_truth_dir: where per-sequence ground-truth Parquet files are looked up;
            default ``<root>/../ground_truth`` or ``<root>/ground_truth``, if present.

    Example:
        >>> dataset = RadarScenes("/path/to/RadarScenes")  # doctest: +SKIP
        >>> dataset.sequences["sequence_1"]                 # doctest: +SKIP
        'train'
    """

    def __init__(self, root, ground_truth_dir=None):
        root = Path(root)
        if not (root / layout.SEQUENCES_JSON).is_file() and (root / layout.DATA_DIR / layout.SEQUENCES_JSON).is_file():
            root = root / layout.DATA_DIR
        self.root = root
        sequences_path = root / layout.SEQUENCES_JSON
        content = _load_json(sequences_path)
        entries = _require(content, "sequences", sequences_path, "an object of sequence name -> entry")
        if not isinstance(entries, dict):
            raise RadarScenesFormatError(sequences_path, "sequences", "an object", type(entries).__name__)
        self.sequences: dict[str, str] = {}
        for name, entry in entries.items():
            category = _require(entry, "category", sequences_path, "a string category", f"sequences.{name}.")
            if category not in layout.SEQUENCE_CATEGORIES:  # a typo would become a split of its own
                raise RadarScenesFormatError(sequences_path, f"sequences.{name}.category",
                                             f"one of the known categories {list(layout.SEQUENCE_CATEGORIES)}",
                                             repr(category))
            self.sequences[name] = str(category)
        self.mountings, self.mounting_source = self._read_mountings()
        if ground_truth_dir is None:
            for candidate in (root.parent / layout.GROUND_TRUTH_DIR, root / layout.GROUND_TRUTH_DIR):
                if candidate.is_dir():
                    ground_truth_dir = candidate
                    break
        self.ground_truth_dir = Path(ground_truth_dir) if ground_truth_dir is not None else None

    def _read_mountings(self) -> tuple[dict[int, tuple[float, float, float]], str]:
        path = self.root / layout.SENSORS_JSON
        if not path.is_file() and (self.root / "sensor.json").is_file():  # the website's spelling
            path = self.root / "sensor.json"
        if not path.is_file():
            return dict(layout.DEFAULT_MOUNTINGS), "default"
        content = _load_json(path)
        mountings = {}
        for sensor_id in layout.DEFAULT_MOUNTINGS:
            entry = _require(content, f"radar_{sensor_id}", path, "a mounting {x, y, yaw}")
            values = []
            for key in ("x", "y", "yaw"):
                value = _require(entry, key, path, "a number", f"radar_{sensor_id}.")
                if not isinstance(value, (int, float)) or not np.isfinite(value):
                    raise RadarScenesFormatError(path, f"radar_{sensor_id}.{key}", "a finite number", repr(value))
                values.append(float(value))
            mountings[sensor_id] = tuple(values)
        return mountings, str(path)

    def sequence_names(self, categories=None) -> list[str]:
        """Names in natural order (sequence_2 before sequence_10), optionally filtered."""

        def natural(name: str):
            digits = "".join(ch for ch in name if ch.isdigit())
            return (int(digits) if digits else float("inf"), name)

        names = [n for n, c in self.sequences.items() if categories is None or c in categories]
        return sorted(names, key=natural)

    def sequence_dir(self, name: str) -> Path:
        """``<root>/<name>`` (official: next to sequences.json), else ``<root>/data/<name>``."""
        beside = self.root / name
        if beside.is_dir() or not (self.root / layout.DATA_DIR / name).is_dir():
            return beside
        return self.root / layout.DATA_DIR / name

    def ground_truth_path(self, name: str) -> Path | None:
        """The simulator's ground-truth Parquet of a sequence, if there is one."""
        if self.ground_truth_dir is None:
            return None
        path = self.ground_truth_dir / f"{name}.parquet"
        return path if path.is_file() else None

    def read_sequence(self, name: str, fields=None, float_dtype=np.float64) -> SequenceData:
        """Read and validate one sequence.

        Args:
            name: the sequence's name in ``sequences.json``.
            fields: radar_data fields to load (default all; ``timestamp`` always). The
                NaN check covers the loaded float fields.
            float_dtype: dtype of float fields (float64; float32 avoids a copy when
                the file stores float32).

        Raises:
            RadarScenesFormatError: a file or field is missing, of the wrong type, or
                timestamps / scene chain / radar_indices are inconsistent.
        """
        if name not in self.sequences:
            raise KeyError(f"{self.root / layout.SEQUENCES_JSON}: no sequence {name!r}")
        folder = self.sequence_dir(name)
        scenes_path = folder / layout.SCENES_JSON
        h5_path = folder / layout.RADAR_H5
        scenes_json = _load_json(scenes_path)
        if not h5_path.is_file():
            raise RadarScenesFormatError(h5_path, "<file>", "an existing HDF5 file", "no such file")
        try:
            with h5py.File(h5_path, "r") as h5:
                radar = _read_compound(h5, "radar_data", layout.RADAR_FIELDS, h5_path, fields, float_dtype)
                odometry = _read_compound(h5, "odometry", layout.ODOMETRY_FIELDS, h5_path, None, np.float64)
        except OSError as err:  # truncated or not HDF5 at all
            raise RadarScenesFormatError(h5_path, "<file>", "a readable HDF5 file", str(err)) from err
        rows_total = len(radar["timestamp"])
        _check_increasing(odometry["timestamp"], h5_path, "odometry/timestamp", strict=True)
        _check_increasing(radar["timestamp"], h5_path, "radar_data/timestamp", strict=False)
        scenes = _read_scenes(scenes_json, scenes_path, rows_total, len(odometry["timestamp"]))
        row_scene, covered = _assign_rows(scenes, rows_total)
        ts_row = radar["timestamp"]
        mismatch = covered & (ts_row != scenes.timestamp[np.maximum(row_scene, 0)])
        if mismatch.any():
            row = int(np.flatnonzero(mismatch)[0])
            raise RadarScenesFormatError(
                h5_path, "radar_data/timestamp",
                "each row's timestamp equal to its scene's timestamp (scenes.json radar_indices)",
                f"row {row} has {int(ts_row[row])}, its scene {int(scenes.timestamp[row_scene[row]])}",
            )
        finite = np.ones(rows_total, dtype=bool)
        for key in _FLOAT_FIELDS:
            if key in radar:
                finite &= np.isfinite(radar[key])
        keep = finite & covered
        nan_rows = int((~finite).sum())
        unscened = int((finite & ~covered).sum())
        row_index = None
        if not keep.all():
            radar = {key: value[keep] for key, value in radar.items()}
            row_scene = row_scene[keep]
            row_index = np.flatnonzero(keep)
        return SequenceData(
            name=name, category=self.sequences[name], path=folder, radar=radar, odometry=odometry,
            scenes=scenes, row_scene=row_scene, rows_total=rows_total, nan_rows=nan_rows,
            unscened_rows=unscened, row_index=row_index,
            meta={k: scenes_json.get(k) for k in ("sequence_name", "first_timestamp", "last_timestamp")},
        )


def _read_compound(h5: h5py.File, dataset_name: str, spec, path: Path, wanted, float_dtype) -> dict[str, np.ndarray]:
    if dataset_name not in h5:
        raise RadarScenesFormatError(path, dataset_name, "a root compound dataset", "missing")
    dataset = h5[dataset_name]
    if not isinstance(dataset, h5py.Dataset) or dataset.dtype.names is None:
        raise RadarScenesFormatError(path, dataset_name, "a compound dataset", str(getattr(dataset, "dtype", type(dataset))))
    names = set(dataset.dtype.names)
    kinds = dict(spec)
    load = [n for n, _ in spec]
    if wanted is not None:
        wanted = set(wanted) | {"timestamp"}
        load = [n for n in load if n in wanted]
    for name in load:
        if name not in names:
            raise RadarScenesFormatError(path, f"{dataset_name}/{name}", f"a field of kind {kinds[name]!r}", "missing")
        _check_kind(dataset.dtype.fields[name][0], kinds[name], path, f"{dataset_name}/{name}")
    try:
        # One contiguous read of whole records is ~2x faster than h5py's field selection.
        raw = dataset[...]
    except OSError as err:
        raise RadarScenesFormatError(path, dataset_name, "readable data", str(err)) from err
    out = {}
    for name in load:
        column = raw[name]
        kind = kinds[name]
        if kind == "S":
            out[name] = _as_bytes(column)
        elif kind == "i":
            if column.dtype.kind == "u" and column.size and column.max() > np.iinfo(np.int64).max:
                raise RadarScenesFormatError(path, f"{dataset_name}/{name}", "values below 2**63", str(column.max()))
            out[name] = column.astype(_SMALL_INTS.get(name, np.int64))
        else:
            out[name] = column.astype(float_dtype, copy=False)
    return out


def _check_kind(dtype: np.dtype, kind: str, path: Path, name: str):
    base = h5py.check_string_dtype(dtype) if dtype.kind == "O" else None
    ok = {
        "i": dtype.kind in "iu",
        "f": dtype.kind == "f",
        "S": dtype.kind in "SU" or base is not None or h5py.check_vlen_dtype(dtype) in (bytes, str),
    }[kind]
    if not ok:
        expected = {"i": "an integer dtype", "f": "a floating dtype", "S": "a byte-string dtype"}[kind]
        raise RadarScenesFormatError(path, name, expected, f"dtype {dtype}")


def _as_bytes(column: np.ndarray) -> np.ndarray:
    """Ids as fixed-width bytes whatever the file used (fixed S, U or variable length)."""
    if column.dtype.kind == "S":
        return column
    if column.dtype.kind == "U":
        return np.char.encode(column, "utf-8")
    values = [v.encode("utf-8") if isinstance(v, str) else bytes(v) for v in column]
    return np.array(values, dtype="S") if values else np.zeros(0, dtype="S1")


def _check_increasing(values: np.ndarray, path: Path, name: str, strict: bool):
    if values.size < 2:
        return
    bad = values[1:] <= values[:-1] if strict else values[1:] < values[:-1]
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        order = "strictly increasing" if strict else "non-decreasing"
        raise RadarScenesFormatError(path, name, f"{order} values", f"{int(values[i])} then {int(values[i + 1])} at index {i}")


def _read_scenes(content: dict, path: Path, n_rows: int, n_odometry: int) -> SceneTable:
    first = _require(content, "first_timestamp", path, "an integer timestamp")
    entries = _require(content, "scenes", path, "an object of timestamp -> scene")
    if not isinstance(entries, dict) or not entries:
        raise RadarScenesFormatError(path, "scenes", "a non-empty object", type(entries).__name__)
    chain = []
    current = first
    seen = set()
    while current is not None:
        key = str(current)
        scene = entries.get(key)
        if scene is None:
            raise RadarScenesFormatError(path, f"scenes.{key}", "a scene for every timestamp in the next_timestamp chain", "missing")
        if key in seen:
            raise RadarScenesFormatError(path, f"scenes.{key}.next_timestamp", "a chain without cycles", "a repeated timestamp")
        seen.add(key)
        try:
            chain.append((int(key), scene["sensor_id"], scene["odometry_index"], scene["radar_indices"]))
            current = scene["next_timestamp"]
        except (KeyError, TypeError):
            for required in ("sensor_id", "next_timestamp", "odometry_index", "radar_indices"):
                _require(scene, required, path, "a value", f"scenes.{key}.")
            raise
    if len(chain) != len(entries):
        raise RadarScenesFormatError(path, "scenes", f"all {len(entries)} scenes reachable from first_timestamp via next_timestamp", f"{len(chain)} reachable")
    timestamp = np.array([c[0] for c in chain], dtype=np.int64)
    _check_increasing(timestamp, path, "scenes (chain order)", strict=True)
    try:
        indices = np.array([c[3] for c in chain], dtype=np.int64).reshape(len(chain), 2)
    except (ValueError, TypeError) as err:
        raise RadarScenesFormatError(path, "scenes.*.radar_indices", "pairs [start, end) of integers", str(err)) from err
    start, end = indices[:, 0], indices[:, 1]
    if (start < 0).any() or (end < start).any() or (end > n_rows).any() or (start[1:] < end[:-1]).any():
        raise RadarScenesFormatError(path, "scenes.*.radar_indices", f"ordered, non-overlapping [start, end) within 0..{n_rows}")
    odometry_index = np.array([c[2] for c in chain], dtype=np.int64)
    if ((odometry_index < 0) | (odometry_index >= n_odometry)).any():
        raise RadarScenesFormatError(path, "scenes.*.odometry_index", f"indices within 0..{n_odometry - 1}")
    sensor_id = np.array([c[1] for c in chain], dtype=np.int64)
    if not np.isin(sensor_id, list(layout.DEFAULT_MOUNTINGS)).all():
        raise RadarScenesFormatError(path, "scenes.*.sensor_id", "sensor ids 1..4", str(sorted(set(sensor_id.tolist()))))
    return SceneTable(
        timestamp=timestamp, sensor_id=sensor_id.astype(np.int8), start=start, end=end,
        odometry_index=odometry_index, image_name=[str(entries[str(c[0])].get("image_name", "")) for c in chain],
    )


def _assign_rows(scenes: SceneTable, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Scene index of every radar row (-1 where no scene's radar_indices covers it)."""
    row_scene = np.full(n_rows, -1, dtype=np.int64)
    lengths = scenes.end - scenes.start
    if lengths.sum():
        rows = np.repeat(scenes.start - np.cumsum(np.r_[0, lengths[:-1]]), lengths) + np.arange(lengths.sum())
        row_scene[rows] = np.repeat(np.arange(len(scenes)), lengths)
    return row_scene, row_scene >= 0

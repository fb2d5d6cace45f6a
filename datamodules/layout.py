"""Facts of the RadarScenes layout and of the radar model, stated once.

Everything the reader, the simulator and the converter must agree on lives here: file
and field names, label ids, default sensor mountings, the radar noise model and the
manoeuvre codes of the simulator's ground truth.

Example:
    >>> from datamodules.layout import Label, RadarNoise
    >>> int(Label.TRUCK)
    2
    >>> round(float(RadarNoise().azimuth_std(0.0)), 5)
    0.00873
"""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass

import numpy as np

SEQUENCES_JSON = "sequences.json"
SENSORS_JSON = "sensors.json"
RADAR_H5 = "radar_data.h5"
SCENES_JSON = "scenes.json"
CAMERA_DIR = "camera"
DATA_DIR = "data"
# Simulator-only additions, outside data/ so the official layout stays untouched.
GROUND_TRUTH_DIR = "ground_truth"
SIMULATION_JSON = "simulation.json"

# radar_data fields in file order, with the numpy kind each must have ("i": any integer,
# "f": float, "S": bytes or str).
RADAR_FIELDS: tuple[tuple[str, str], ...] = (
    ("timestamp", "i"),
    ("sensor_id", "i"),
    ("range_sc", "f"),
    ("azimuth_sc", "f"),
    ("rcs", "f"),
    ("vr", "f"),
    ("vr_compensated", "f"),
    ("x_cc", "f"),
    ("y_cc", "f"),
    ("x_seq", "f"),
    ("y_seq", "f"),
    ("uuid", "S"),
    ("track_id", "S"),
    ("label_id", "i"),
)
ODOMETRY_FIELDS: tuple[tuple[str, str], ...] = (
    ("timestamp", "i"),
    ("x_seq", "f"),
    ("y_seq", "f"),
    ("yaw_seq", "f"),
    ("vx", "f"),
    ("yaw_rate", "f"),
)
SCENE_KEYS = (
    "sensor_id",
    "prev_timestamp",
    "next_timestamp",
    "prev_timestamp_same_sensor",
    "next_timestamp_same_sensor",
    "odometry_timestamp",
    "odometry_index",
    "image_name",
    "radar_indices",
)


class Label(enum.IntEnum):
    """RadarScenes semantic label ids (radar_scenes.labels.Label)."""

    CAR = 0
    LARGE_VEHICLE = 1
    TRUCK = 2
    BUS = 3
    TRAIN = 4
    BICYCLE = 5
    MOTORIZED_TWO_WHEELER = 6
    PEDESTRIAN = 7
    PEDESTRIAN_GROUP = 8
    ANIMAL = 9
    OTHER = 10
    STATIC = 11


# sequences.json categories the project knows, each the name of its Parquet split:
# RadarScenes' own (train, validation), the simulator's held-out traffic (test: nothing trains
# or selects on it; a real copy has none, and the converter can make it from every other
# validation sequence, see datamodules.conversion_inputs.ConvertOptions.test_from_validation) and its two test drives
# (eight, follow). Any other category is refused by name (a typo would otherwise become a
# split of its own).
SEQUENCE_CATEGORIES = ("train", "validation", "test", "eight", "follow")

# Physical plausibility bounds the converter checks every value it uses against: a value
# outside is a corrupt row, not a measurement. Generous on purpose (RadarScenes' radars
# reach ~100 m; no road vehicle drives 200 m/s), so a real detection never trips them,
# while 1e30 or 3e38 (which float32 arithmetic turns into inf) always does.
MAX_RANGE_M = 1000.0  # 0 < range_sc < this
MAX_AZIMUTH_RAD = math.pi  # |azimuth_sc| <= this (an angle of the sensor's field of view)
MAX_SPEED_M_S = 200.0  # |vr_compensated|, |odometry vx|, |ground-truth vx, vy| < this (720 km/h)
MAX_COORDINATE_M = 1e6  # |x|, |y| of any position, car or sequence frame (odometry, detections, ground truth) < this
MAX_YAW_RAD = 1e3  # |odometry yaw_seq| < this (wrapped or unwrapped: ~160 turns)
MAX_YAW_RATE_RAD_S = 10.0  # |odometry yaw_rate| < this
MAX_ACCELERATION_M_S2 = 100.0  # |ground-truth ax, ay| < this (10 g)
# A cluster (one track_id in one scan) whose detections spread wider than this (the
# diagonal of their bounding box) is not one vehicle: the longest road vehicles allowed in
# Germany, where RadarScenes was recorded, are 25.25 m. Such clusters are counted and
# warned about (two objects sharing a track_id), not changed.
MAX_CLUSTER_SPREAD_M = 30.0

# The paper's targets: motorized vehicles with at least four wheels.
ROAD_VEHICLE_LABELS = (Label.CAR, Label.LARGE_VEHICLE, Label.TRUCK, Label.BUS)

# radar_scenes.sensors.RADAR_DEFAULT_MOUNTING: sensor id -> (x, y, yaw) in the car frame.
DEFAULT_MOUNTINGS: dict[int, tuple[float, float, float]] = {
    1: (3.663, -0.873, -1.48418552),
    2: (3.86, -0.70, -0.436185662),
    3: (3.86, 0.70, 0.436),
    4: (3.663, 0.873, 1.484),
}


class Manoeuvre(enum.IntEnum):
    """What a simulated object is driving at an instant (ground-truth column ``manoeuvre``)."""

    STANDSTILL = 0
    CRUISE = 1
    ACCELERATE = 2
    DECELERATE = 3
    BRAKE = 4
    TURN_LEFT = 5
    TURN_RIGHT = 6
    LANE_CHANGE_LEFT = 7
    LANE_CHANGE_RIGHT = 8
    WALK = 9  # pedestrians and cyclists: a slow random heading walk


@dataclass(frozen=True)
class RadarNoise:
    """Polar measurement noise of one radar, the simulator's truth and the converter's R.

    Standard deviations, not resolutions: range 0.10 m (resolution 0.15 m), azimuth
    0.5 deg at boresight growing quadratically to 2.0 deg at the FOV edge, Doppler
    0.10 m/s. ``unobserved_velocity_std`` is the standard deviation given to a
    velocity direction the Doppler values cannot observe (the tangential direction of
    a single-point or collinear cluster): large against any road user's speed, finite so
    R stays positive definite, and small enough (30 m/s, variance 900) that the float32
    condition number of R stays below ~1e6.

    Example:
        >>> noise = RadarNoise()
        >>> bool(noise.azimuth_std(noise.fov_half) > noise.azimuth_std(0.0))
        True
    """

    range_std: float = 0.10
    azimuth_std_boresight: float = math.radians(0.5)
    azimuth_std_edge: float = math.radians(2.0)
    doppler_std: float = 0.10
    fov_half: float = math.radians(65.0)
    max_range: float = 100.0
    unobserved_velocity_std: float = 30.0
    # A velocity direction is used only where its least-squares std is below this (m/s);
    # see datamodules.selection.doppler_velocity.
    observable_velocity_std: float = 5.0

    def azimuth_std(self, azimuth_sc):
        """Azimuth standard deviation (rad) at sensor azimuth ``azimuth_sc`` (rad)."""
        edge = np.minimum(np.abs(azimuth_sc) / self.fov_half, 1.0)
        return self.azimuth_std_boresight + (self.azimuth_std_edge - self.azimuth_std_boresight) * edge**2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "RadarNoise":
        known = {k: float(v) for k, v in values.items() if k in cls.__dataclass_fields__}
        return cls(**known)

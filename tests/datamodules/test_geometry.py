"""Frame transforms against the official helper's formulas, on formulas and on simulated files."""

from __future__ import annotations

import h5py
import json

import numpy as np

from datamodules import geometry
from datamodules.layout import DEFAULT_MOUNTINGS


def official_trafo_matrix_seq_to_car(x_car, y_car, yaw_car):
    """radar_scenes.coordinate_transformation.trafo_matrix_seq_to_car, restated."""
    c, s = np.cos(yaw_car), np.sin(yaw_car)
    return np.array([[c, s, -x_car * c - y_car * s], [-s, c, x_car * s - y_car * c], [0, 0, 1]])


def test_sequence_to_car_matches_the_official_matrix_and_inverts_car_to_sequence():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 50, (20, 2))
    for pose in [(0.0, 0.0, 0.0), (12.0, -3.0, 0.7), (-250.0, 1000.0, -2.9)]:
        matrix = official_trafo_matrix_seq_to_car(*pose)
        expected = (matrix @ np.c_[pts, np.ones(len(pts))].T).T[:, :2]
        got = np.stack(geometry.sequence_to_car(pts[:, 0], pts[:, 1], *pose), axis=1)
        np.testing.assert_allclose(got, expected, atol=1e-9)
        back = np.stack(geometry.car_to_sequence(got[:, 0], got[:, 1], *pose), axis=1)
        np.testing.assert_allclose(back, pts, atol=1e-9)
        inverse = np.linalg.inv(matrix)
        np.testing.assert_allclose((inverse @ np.c_[got, np.ones(len(got))].T).T[:, :2], pts, atol=1e-9)


def test_sensor_to_car_and_doppler_compensation_formulas():
    x, y = geometry.sensor_to_car(10.0, 0.1, *DEFAULT_MOUNTINGS[3])
    phi = 0.1 + DEFAULT_MOUNTINGS[3][2]
    assert np.isclose(x, 3.86 + 10 * np.cos(phi)) and np.isclose(y, 0.70 + 10 * np.sin(phi))
    # A static point seen while driving at 10 m/s turning at 0.2 rad/s: compensated Doppler 0.
    mx, my, myaw = DEFAULT_MOUNTINGS[2]
    svx, svy = geometry.sensor_velocity(10.0, 0.2, mx, my)
    assert np.isclose(svx, 10.0 - 0.2 * my) and np.isclose(svy, 0.2 * mx)
    vr = -(svx * np.cos(0.3 + myaw) + svy * np.sin(0.3 + myaw))
    assert np.isclose(geometry.compensate_doppler(vr, 0.3, myaw, svx, svy), 0.0)


def test_polar_covariance_is_the_jacobian_form():
    r, a, sr, sa = 20.0, 0.4, 0.1, 0.01
    J = np.array([[np.cos(a), -r * np.sin(a)], [np.sin(a), r * np.cos(a)]])
    expected = J @ np.diag([sr**2, sa**2]) @ J.T
    cxx, cxy, cyy = geometry.polar_position_covariance(r, a, sr, sa)
    np.testing.assert_allclose([[cxx, cxy], [cxy, cyy]], expected, rtol=1e-12)


def test_simulated_files_obey_sensor_car_sequence_chain_and_compensation(smoke_root):
    folder = smoke_root / "data" / "sequence_1"
    with h5py.File(folder / "radar_data.h5") as h5:
        radar, odometry = h5["radar_data"][:], h5["odometry"][:]
    scenes = json.loads((folder / "scenes.json").read_text())["scenes"]
    row_odometry = np.empty(len(radar), dtype=np.int64)
    for scene in scenes.values():
        start, end = scene["radar_indices"]
        row_odometry[start:end] = scene["odometry_index"]
    mount = np.array([DEFAULT_MOUNTINGS[int(s)] for s in radar["sensor_id"]])
    rng_, az = radar["range_sc"].astype(float), radar["azimuth_sc"].astype(float)
    x_cc, y_cc = geometry.sensor_to_car(rng_, az, mount[:, 0], mount[:, 1], mount[:, 2])
    np.testing.assert_allclose(radar["x_cc"], x_cc, atol=2e-3)
    np.testing.assert_allclose(radar["y_cc"], y_cc, atol=2e-3)
    odo = odometry[row_odometry]
    for k in range(0, len(radar), 997):  # the official helper, one scene pose at a time
        matrix = official_trafo_matrix_seq_to_car(float(odo["x_seq"][k]), float(odo["y_seq"][k]), float(odo["yaw_seq"][k]))
        car = matrix @ np.array([radar["x_seq"][k], radar["y_seq"][k], 1.0])
        np.testing.assert_allclose(car[:2], [radar["x_cc"][k], radar["y_cc"][k]], atol=5e-3)
    svx, svy = geometry.sensor_velocity(odo["vx"].astype(float), odo["yaw_rate"].astype(float), mount[:, 0], mount[:, 1])
    compensated = geometry.compensate_doppler(radar["vr"].astype(float), az, mount[:, 2], svx, svy)
    np.testing.assert_allclose(radar["vr_compensated"], compensated, atol=2e-3)

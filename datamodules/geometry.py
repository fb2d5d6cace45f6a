"""Frame transforms of RadarScenes: sensor -> car -> sequence, and Doppler compensation.

Car frame: origin at the rear-axle centre, x forward, y left. A detection's line of
sight in the car frame has angle ``phi = azimuth_sc + yaw_sensor``. The sequence frame is
the world frame of one recording; the ego pose in it is ``(x_seq, y_seq, yaw_seq)`` of
the odometry. ``sequence_to_car`` is the official helper's
``radar_scenes.coordinate_transformation.trafo_matrix_seq_to_car`` written out.

All functions take numpy arrays (or scalars) and broadcast.

Example:
    >>> import numpy as np
    >>> x, y = car_to_sequence(np.array([1.0]), np.array([0.0]), 10.0, 5.0, np.pi / 2)
    >>> np.round([x[0], y[0]], 6).tolist()
    [10.0, 6.0]
"""

from __future__ import annotations

import numpy as np


def sensor_to_car(range_sc, azimuth_sc, mount_x, mount_y, mount_yaw):
    """Polar detection of a sensor -> car-frame position ``(x_cc, y_cc)``.

    Example:
        >>> x, y = sensor_to_car(10.0, 0.0, 3.86, 0.70, 0.0)
        >>> round(float(x), 2), round(float(y), 2)
        (13.86, 0.7)
    """
    phi = azimuth_sc + mount_yaw
    return mount_x + range_sc * np.cos(phi), mount_y + range_sc * np.sin(phi)


def car_to_sequence(x_cc, y_cc, ego_x, ego_y, ego_yaw):
    """Car-frame position -> sequence-frame position, given the ego pose.

    Example:
        >>> x, y = car_to_sequence(0.0, 0.0, 3.0, 4.0, 1.0)
        >>> float(x), float(y)
        (3.0, 4.0)
    """
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    return ego_x + c * x_cc - s * y_cc, ego_y + s * x_cc + c * y_cc


def sequence_to_car(x_seq, y_seq, ego_x, ego_y, ego_yaw):
    """Sequence-frame position -> car-frame position (the official helper's matrix).

    The helper's homogeneous matrix is ``[[c, s, -x c - y s], [-s, c, x s - y c]]``.

    Example:
        >>> x, y = sequence_to_car(3.0, 4.0, 3.0, 4.0, 1.0)
        >>> round(float(x), 9), round(float(y), 9)
        (0.0, 0.0)
    """
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    return (
        c * x_seq + s * y_seq - ego_x * c - ego_y * s,
        -s * x_seq + c * y_seq + ego_x * s - ego_y * c,
    )


def rotate(vx, vy, angle):
    """Rotate vectors ``(vx, vy)`` by ``angle`` (rad), counter-clockwise.

    Example:
        >>> vx, vy = rotate(1.0, 0.0, np.pi / 2)
        >>> round(float(vx), 6), round(float(vy), 6)
        (0.0, 1.0)
    """
    c, s = np.cos(angle), np.sin(angle)
    return c * vx - s * vy, s * vx + c * vy


def sensor_velocity(ego_speed, ego_yaw_rate, mount_x, mount_y):
    """Over-ground velocity of a sensor mounted at ``(mount_x, mount_y)``, in car axes.

    ``v_sensor = (vx - omega * y_s, omega * x_s)`` for a car moving forward at ``vx``
    with yaw rate ``omega`` (no side slip at the rear axle).

    Example:
        >>> sensor_velocity(10.0, 0.0, 3.0, 1.0)
        (10.0, 0.0)
    """
    return ego_speed - ego_yaw_rate * mount_y, ego_yaw_rate * mount_x


def compensate_doppler(vr, azimuth_sc, mount_yaw, sensor_vx, sensor_vy):
    """Ego-motion compensation: ``vr_compensated = vr + v_sensor . (cos phi, sin phi)``.

    Example:
        >>> float(compensate_doppler(-10.0, 0.0, 0.0, 10.0, 0.0))  # a static target ahead
        0.0
    """
    phi = azimuth_sc + mount_yaw
    return vr + sensor_vx * np.cos(phi) + sensor_vy * np.sin(phi)


def polar_position_covariance(range_, angle, range_std, azimuth_std):
    """Covariance of ``r (cos a, sin a)`` given independent range and angle noise.

    ``J diag(sr^2, sa^2) J^T`` with ``J = [[cos a, -r sin a], [sin a, r cos a]]``; the
    angle ``a`` is the line of sight in whichever frame the position is expressed.

    Returns:
        ``(cxx, cxy, cyy)`` arrays.

    Example:
        >>> cxx, cxy, cyy = polar_position_covariance(10.0, 0.0, 0.1, 0.01)
        >>> round(float(cxx), 6), round(float(cxy), 6), round(float(cyy), 6)
        (0.01, 0.0, 0.01)
    """
    c, s = np.cos(angle), np.sin(angle)
    var_r = np.square(range_std)
    var_t = np.square(range_ * azimuth_std)  # tangential variance in m^2
    return var_r * c * c + var_t * s * s, (var_r - var_t) * c * s, var_r * s * s + var_t * c * c


def wrap_angle(angle):
    """Wrap angles to ``[-pi, pi)``.

    Example:
        >>> round(float(wrap_angle(3 * np.pi / 2)), 6)
        -1.570796
    """
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi

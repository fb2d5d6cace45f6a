"""Measurement models: what a sensor reports about the 6-D state, injected into the filters.

A model gives its dimension ``n``, the prediction ``h(x, context)``, its Jacobian, a
residual that wraps angles, and a first estimate of position and velocity from one
measurement (a track's start). ``context`` holds the per-point quantities the model needs
beyond the state (a radar's pose), read from the step's tensordict under
``("measurement", ...)`` keys named by :attr:`MeasurementModel.context_keys`.

* :class:`PositionVelocity`: ``z = (x, y, vx, vy)``, ``H = [I₄ 0]``: the default, computed by
  the fused kernels and the exact Kalman update.
* :class:`Position`: ``z = (x, y)``, a camera's or lidar's box centre (linear).
* :class:`RadarDetection`: ``z = (range, azimuth, range rate)`` of one detection in the frame
  of a sensor whose pose in the tracking frame is given per point (nonlinear: the Kalman
  filter becomes an EKF, or use the unscented filter).

Example:
    >>> import torch
    >>> from estimators.measurements import RadarDetection
    >>> radar = RadarDetection()
    >>> state = torch.tensor([[10.0, 0.0, -5.0, 0.0, 0.0, 0.0]])   # 10 m ahead, approaching
    >>> pose = torch.tensor([[0.0, 0.0, 0.0]])                      # sensor at the origin, facing x
    >>> radar.h(state, {radar.context_keys[0]: pose})
    tensor([[10.,  0., -5.]])
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from estimators import backends, keys

# The radar's pose (x, y, yaw) in the tracking frame per point; azimuth is measured from the
# sensor's boresight (yaw), counter-clockwise.
SENSOR_POSE = keys.MEASUREMENT_SENSOR_POSE


def wrap_angle(angle: Tensor) -> Tensor:
    """``angle`` mapped into ``[-π, π)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


class MeasurementModel(nn.Module):
    """Base class: ``z = h(x, context) + v``, ``v ~ N(0, R)`` with ``R`` given per point.

    Subclasses set :attr:`names` (one per component), :attr:`angular` (which components are
    angles, wrapped in residuals), :attr:`context_keys` and :attr:`context_dims` (the extra
    per-point inputs), and implement :meth:`h`, :meth:`jacobian` and :meth:`initial_state`.
    A linear model sets :attr:`linear` and gives its constant matrix in :meth:`jacobian`.
    """

    names: tuple[str, ...] = ()
    angular: tuple[bool, ...] = ()
    context_keys: tuple = ()
    context_dims: tuple[int, ...] = ()
    linear: bool = False

    @property
    def dim(self) -> int:
        """``n``, the number of components of one measurement."""
        return len(self.names)

    def h(self, state: Tensor, context: dict) -> Tensor:
        """The predicted measurement ``[*B, n]`` of ``state [*B, 6]`` (context entries ``[*B, k]``)."""
        raise NotImplementedError

    def jacobian(self, state: Tensor, context: dict) -> Tensor:
        """``∂h/∂x`` at ``state``: ``[*B, n, 6]``."""
        raise NotImplementedError

    def residual(self, z: Tensor, predicted: Tensor) -> Tensor:
        """``z − predicted`` with angular components wrapped into ``[-π, π)``."""
        difference = z - predicted
        if not any(self.angular):
            return difference
        angular = torch.tensor(self.angular, device=z.device)
        return torch.where(angular, wrap_angle(difference), difference)

    def initial_state(self, z: Tensor, R: Tensor, context: dict) -> tuple[Tensor, Tensor]:
        """Position and velocity ``[*B, 4]`` with covariance ``[*B, 4, 4]`` from one measurement
        ``z [*B, n]``, ``R [*B, n, n]``: where a track starts."""
        raise NotImplementedError

    def context_spec_shapes(self, batch_shape, n_points: int) -> dict:
        """The shape of each context key for ``batch_shape`` tracks and ``n_points`` points."""
        return {key: (*batch_shape, n_points, dim) for key, dim in zip(self.context_keys, self.context_dims)}


class _ObservedStates(MeasurementModel):
    """A linear model that observes the first ``dim`` states directly: ``H = [I_dim 0]``."""

    linear = True

    def h(self, state, context):
        return state[..., : self.dim]

    def jacobian(self, state, context):
        selection = torch.eye(self.dim, keys.STATE_DIM, dtype=state.dtype, device=state.device)
        return selection.expand(*state.shape[:-1], self.dim, keys.STATE_DIM)


class PositionVelocity(_ObservedStates):
    """``z = (x, y, vx, vy)``: ``H = [I₄ 0]``, the schema's default measurement.

    The fused kernels and the dense differentiable path compute exactly this model.

    Example:
        >>> import torch
        >>> PositionVelocity().jacobian(torch.zeros(2, 6), {}).shape
        torch.Size([2, 4, 6])
    """

    names = keys.MEASUREMENT_NAMES
    angular = (False,) * 4

    def initial_state(self, z, R, context):
        return z, R


class Position(_ObservedStates):
    """``z = (x, y)``: a position-only sensor (a camera's or lidar's object centre).

    A track starts at the measured position with velocity 0 and a prior velocity std of
    ``initial_velocity_std`` per axis: one position says nothing about the velocity.

    Args:
        initial_velocity_std: prior std of each velocity component at a track's start (m/s).

    Example:
        >>> import torch
        >>> mean, cov = Position(initial_velocity_std=10.0).initial_state(
        ...     torch.tensor([[1.0, 2.0]]), torch.eye(2)[None], {})
        >>> mean.tolist(), cov[0, 2, 2].item()
        ([[1.0, 2.0, 0.0, 0.0]], 100.0)
    """

    names = keys.MEASUREMENT_NAMES[:2]
    angular = (False, False)

    def __init__(self, initial_velocity_std: float = 20.0) -> None:
        super().__init__()
        if not initial_velocity_std > 0:
            raise ValueError(f"initial_velocity_std must be positive, got {initial_velocity_std}")
        self.initial_velocity_std = float(initial_velocity_std)

    def initial_state(self, z, R, context):
        batch = z.shape[:-1]
        mean = torch.cat([z, z.new_zeros(*batch, 2)], -1)
        cov = z.new_zeros(*batch, 4, 4)
        cov[..., :2, :2] = R
        cov[..., 2, 2] = cov[..., 3, 3] = self.initial_velocity_std**2
        return mean, cov

    def extra_repr(self) -> str:
        return f"initial_velocity_std={self.initial_velocity_std:g}"


class RadarDetection(MeasurementModel):
    """One radar detection: range, azimuth and ego-compensated range rate, in a sensor's frame.

    With the sensor at ``s = (sx, sy)`` facing ``yaw`` (per point, ``("measurement",
    "sensor_pose")``) and ``d = p − s``: ``range = |d|``, ``azimuth = atan2(d_y, d_x) − yaw``
    (wrapped) and ``range_rate = d·v / |d|``, the target's velocity over ground along the
    line of sight (what RadarScenes' ``vr_compensated`` is). A track starts at the polar point
    converted to Cartesian with its first-order covariance; the detection's range rate gives
    the radial velocity, and the tangential one gets a prior std of ``tangential_velocity_std``.

    Args:
        tangential_velocity_std: prior std of the velocity across the line of sight at a
            track's start (m/s).

    Example:
        >>> import torch
        >>> radar = RadarDetection()
        >>> mean, cov = radar.initial_state(torch.tensor([[10.0, 0.0, -5.0]]),
        ...     torch.diag(torch.tensor([0.01, 1e-4, 0.01]))[None], {SENSOR_POSE: torch.zeros(1, 3)})
        >>> mean[0, :3].tolist()
        [10.0, 0.0, -5.0]
        >>> round(cov[0, 3, 3].item(), 4)   # tangential: the prior's 20², plus (range rate · σ_azimuth)²
        400.0025
    """

    names = ("range", "azimuth", "range_rate")
    angular = (False, True, False)
    context_keys = (SENSOR_POSE,)
    context_dims = (3,)

    def __init__(self, tangential_velocity_std: float = 20.0) -> None:
        super().__init__()
        if not tangential_velocity_std > 0:
            raise ValueError(f"tangential_velocity_std must be positive, got {tangential_velocity_std}")
        self.tangential_velocity_std = float(tangential_velocity_std)

    @staticmethod
    def _line_of_sight(state: Tensor, pose: Tensor):
        dx, dy = state[..., 0] - pose[..., 0], state[..., 1] - pose[..., 1]
        squared = dx * dx + dy * dy
        # A point on the sensor itself (only padding can be there) gets a finite, unused answer,
        # so that neither the value nor its gradient is NaN.
        safe = squared > torch.finfo(state.dtype).tiny
        dx = torch.where(safe, dx, 1.0)
        squared = torch.where(safe, squared, 1.0)
        return dx, dy, squared, squared.sqrt()

    def h(self, state, context):
        pose = context[SENSOR_POSE]
        dx, dy, _, distance = self._line_of_sight(state, pose)
        azimuth = wrap_angle(torch.atan2(dy, dx) - pose[..., 2])
        range_rate = (dx * state[..., 2] + dy * state[..., 3]) / distance
        return torch.stack([distance, azimuth, range_rate], -1)

    def jacobian(self, state, context):
        dx, dy, squared, distance = self._line_of_sight(state, context[SENSOR_POSE])
        vx, vy = state[..., 2], state[..., 3]
        zero = torch.zeros_like(dx)
        cubed = squared * distance
        cross = vx * dy - vy * dx  # the velocity across the line of sight, times |d|
        rows = [
            [dx / distance, dy / distance, zero, zero],
            [-dy / squared, dx / squared, zero, zero],
            [dy * cross / cubed, -dx * cross / cubed, dx / distance, dy / distance],
        ]
        jac = torch.stack([torch.stack(row, -1) for row in rows], -2)
        return torch.cat([jac, jac.new_zeros(*jac.shape[:-1], 2)], -1)

    def initial_state(self, z, R, context):
        pose = context[SENSOR_POSE]
        distance, bearing, range_rate = z[..., 0], z[..., 1] + pose[..., 2], z[..., 2]
        cos, sin = torch.cos(bearing), torch.sin(bearing)
        zero = torch.zeros_like(cos)
        mean = torch.stack([pose[..., 0] + distance * cos, pose[..., 1] + distance * sin,
                            range_rate * cos, range_rate * sin], -1)
        # First order: d(mean)/d(range, azimuth, range rate), then the unobserved tangential velocity.
        rows = [[cos, -distance * sin, zero], [sin, distance * cos, zero],
                [zero, -range_rate * sin, cos], [zero, range_rate * cos, sin]]
        G = torch.stack([torch.stack(row, -1) for row in rows], -2)
        tangential = torch.stack([zero, zero, -sin, cos], -1)
        cov = G @ R @ G.mT + self.tangential_velocity_std**2 * tangential[..., :, None] * tangential[..., None, :]
        return mean, 0.5 * (cov + cov.mT)

    def extra_repr(self) -> str:
        return f"tangential_velocity_std={self.tangential_velocity_std:g}"


# The kernels and the dense path compute the default model (H = [I₄ 0]) and no other.
backends.register(PositionVelocity, ("h", "jacobian", "residual", "initial_state"))

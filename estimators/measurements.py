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
* :class:`VisibleFace`: the fused ``(x, y, vx, vy)`` of an extended object, whose position lies
  on the faces the sensor sees (an oriented box of the class's nominal size), not at its centre.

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
from estimators.config import Configurable

# The radar's pose (x, y, yaw) in the tracking frame per point; azimuth is measured from the
# sensor's boresight (yaw), counter-clockwise.
SENSOR_POSE = keys.MEASUREMENT_SENSOR_POSE


def wrap_angle(angle: Tensor) -> Tensor:
    """``angle`` mapped into ``[-π, π)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


class MeasurementModel(nn.Module, Configurable):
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
        # Per component (a few): operations only, no tensor constant, so exported programs save.
        return torch.stack([wrap_angle(difference[..., i]) if angle else difference[..., i]
                            for i, angle in enumerate(self.angular)], -1)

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

    The fused kernels and the whole-sequence form compute exactly this model.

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
        mean = torch.cat([z, torch.zeros_like(z)], -1)
        # Blocks, not in-place fills: an exported program then holds no tensor constant.
        zeros = torch.zeros_like(R)
        velocity = torch.diag_embed(torch.full_like(z, self.initial_velocity_std**2))
        return mean, torch.cat([torch.cat([R, zeros], -1), torch.cat([zeros, velocity], -1)], -2)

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


class VisibleFace(MeasurementModel):
    """The fused radar point ``(x, y, vx, vy)`` of an extended object: it lies on the faces
    the sensor sees, not at the centre.

    A radar's reflections come from the object's visible contour, so their mean sits between
    half the width and half the length nearer the sensor than the centre, along the line of
    sight; a centre-point model takes that offset for zero-mean noise. Here ``h`` maps the
    state to the *expected visible point* of an oriented box of ``length`` x ``width`` (the
    object class's nominal size), heading along the velocity, seen from the sensor at ``s``
    (``("measurement", "sensor_pose")``, per point): each visible face weighted by its
    length projected across the line of sight ``u = (c − s)/|c − s|``. With ``a = e·u`` and
    ``b = e⊥·u`` (``e`` the heading), the face midpoints' weighted mean is, in closed form,

        ``p = c − (L W / 2) u / (W |a| + L |b|)``,

    half the length seen end-on, half the width seen side-on, always along ``u``. Below
    ``heading_speed`` the heading is unknown: the denominator blends towards its mean over
    headings, ``2 (W + L) / π``, with weight ``|v|² / (|v|² + heading_speed²)``. The velocity
    components are observed as they are (``v``). The Jacobian is analytic (tested against
    autograd). A track starts at the measured point moved back by the offset the sensor's
    line of sight gives with the measured velocity's heading.

    Args:
        length, width: the box's size (m), the class's nominal one (a car: 4.5 x 1.8).
        heading_speed: the speed (m/s) below which the heading from the velocity is given
            less weight.

    Example:
        >>> import torch
        >>> face = VisibleFace(length=4.0, width=2.0)
        >>> pose = {SENSOR_POSE: torch.zeros(1, 3)}
        >>> ahead = torch.tensor([[20.0, 0.0, 10.0, 0.0, 0.0, 0.0]])  # driving away, seen from behind
        >>> [round(p, 2) for p in face.h(ahead, pose)[0, :2].tolist()]   # half the length nearer
        [18.0, 0.0]
    """

    names = keys.MEASUREMENT_NAMES
    angular = (False,) * 4
    context_keys = (SENSOR_POSE,)
    context_dims = (3,)

    def __init__(self, length: float = 4.5, width: float = 1.8, heading_speed: float = 0.5) -> None:
        super().__init__()
        for name, value in (("length", length), ("width", width), ("heading_speed", heading_speed)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"VisibleFace: {name} must be a positive number of metres (m/s for heading_speed), got {value!r}")
        self.length, self.width, self.heading_speed = float(length), float(width), float(heading_speed)

    def _geometry(self, state: Tensor, pose: Tensor):
        """Everything h and its Jacobian share: the line of sight, the heading and the blend."""
        d = state[..., :2] - pose[..., :2]
        distance = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        safe = distance > torch.finfo(state.dtype).tiny  # a point on the sensor: only padding is there
        # (1, 0) as operations, not a tensor constant: exported programs then save.
        x_axis = torch.cat([torch.ones_like(d[..., :1]), torch.zeros_like(d[..., :1])], -1)
        u = torch.where(safe, d / torch.where(safe, distance, 1.0), x_axis)
        distance = torch.where(safe, distance, 1.0)
        v = state[..., 2:4]
        speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        moving = speed > torch.finfo(state.dtype).tiny
        e = torch.where(moving, v / torch.where(moving, speed, 1.0), x_axis)
        normal = torch.stack([-e[..., 1], e[..., 0]], -1)
        a, b = (e * u).sum(-1, keepdim=True), (normal * u).sum(-1, keepdim=True)
        L, W = self.length, self.width
        mean_denominator = 2.0 * (W + L) / math.pi  # E|a| = E|b| = 2/π over a uniform heading
        v0 = self.heading_speed**2
        weight = speed * speed / (speed * speed + v0)
        denominator = weight * (W * a.abs() + L * b.abs()) + (1 - weight) * mean_denominator
        return dict(u=u, distance=distance, e=e, normal=normal, a=a, b=b, speed=speed, weight=weight, v0=v0,
                    denominator=denominator, mean_denominator=mean_denominator)

    def h(self, state, context):
        g = self._geometry(state, context[SENSOR_POSE])
        half_area = 0.5 * self.length * self.width
        position = state[..., :2] - half_area * g["u"] / g["denominator"]
        return torch.cat([position, state[..., 2:4]], -1)

    def jacobian(self, state, context):
        g = self._geometry(state, context[SENSOR_POSE])
        u, r, e, normal, a, b, D = g["u"], g["distance"], g["e"], g["normal"], g["a"], g["b"], g["denominator"]
        L, W, k = self.length, self.width, 0.5 * self.length * self.width
        eye = torch.eye(2, dtype=state.dtype, device=state.device)
        outer = lambda x, y: x[..., :, None] * y[..., None, :]  # noqa: E731
        projector = (eye - outer(u, u)) / r[..., None]  # du/dc
        # dD/dc: the heading-weighted part through a and b (their derivatives e·du, e⊥·du).
        da_dc = (e[..., None, :] @ projector)[..., 0, :]
        db_dc = (normal[..., None, :] @ projector)[..., 0, :]
        dD_dc = g["weight"] * (W * torch.sign(a) * da_dc + L * torch.sign(b) * db_dc)
        d_position_dc = eye - k * (projector / D[..., None] - outer(u, dD_dc) / (D * D)[..., None])
        # dD/dv: de/dv = e⊥ e⊥ᵀ / |v|, de⊥/dv = −e e⊥ᵀ / |v|, so da/dv = b e⊥ᵀ/|v|, db/dv = −a e⊥ᵀ/|v|;
        # weight·(1/|v|) is written |v| / (|v|² + v0²), finite at rest.
        speed, v0 = g["speed"], g["v0"]
        weight_over_speed = speed / (speed * speed + v0)
        d_heading_part = weight_over_speed * (W * torch.sign(a) * b - L * torch.sign(b) * a) * normal
        heading_denominator = W * a.abs() + L * b.abs()
        d_weight_dv = 2 * v0 * state[..., 2:4] / (speed * speed + v0) ** 2
        dD_dv = d_heading_part + (heading_denominator - g["mean_denominator"]) * d_weight_dv
        d_position_dv = k * outer(u, dD_dv) / (D * D)[..., None]
        zero = state.new_zeros(*state.shape[:-1], 2, 2)
        top = torch.cat([d_position_dc, d_position_dv, zero], -1)
        bottom = torch.cat([zero, eye.expand_as(zero), zero], -1)
        return torch.cat([top, bottom], -2)

    def initial_state(self, z, R, context):
        # The centre that the measured point and velocity put behind it: one fixed-point step
        # (the offset barely changes with a centre shifted by a metre or two along u).
        state = torch.cat([z, z.new_zeros(*z.shape[:-1], 2)], -1)
        offset = self.h(state, context)[..., :2] - z[..., :2]
        return torch.cat([z[..., :2] - offset, z[..., 2:]], -1), R

    def extra_repr(self) -> str:
        return f"length={self.length:g}, width={self.width:g}, heading_speed={self.heading_speed:g}"


class VisibleFaceDetection(RadarDetection):
    """One raw radar detection (range, azimuth, range rate) of an extended object: the
    detection lies on the faces the sensor sees (:class:`VisibleFace`'s expected visible point
    ``p(x)``), not at the centre. ``h(x)`` is :class:`RadarDetection`'s of ``(p(x), v)`` and
    its Jacobian the chain ``∂h_radar/∂(p, v) · ∂(p, v)/∂x``. A track starts at the polar
    conversion moved back by the visible-face offset; one detection's range rate leaves the
    heading unknown, so the start's position covariance adds, along the line of sight, the
    variance of the offset over a uniform heading. The heading comes from a velocity that
    radar observes only radially: an EKF linearised at a wrong heading can diverge (measured
    on data drawn from the model: its position error grows over 40 steps), so
    :class:`~estimators.kalman.UnscentedKalmanFilter` is the filter for this model. Even so
    the start's heading is ambiguous, and on such data about a fifth of the tracks do not
    settle (NEES above 20) while the median NEES is about 4.8.

    Args:
        length, width, heading_speed: as :class:`VisibleFace` (the class's nominal size).
        tangential_velocity_std: as :class:`RadarDetection`.

    Example:
        >>> import torch
        >>> radar = VisibleFaceDetection(length=4.0, width=2.0)
        >>> ahead = torch.tensor([[20.0, 0.0, 10.0, 0.0, 0.0, 0.0]])  # driving away, seen from behind
        >>> [round(v, 1) for v in radar.h(ahead, {SENSOR_POSE: torch.zeros(1, 3)})[0].tolist()]  # half the length nearer
        [18.0, 0.0, 10.0]
    """

    def __init__(self, length: float = 4.5, width: float = 1.8, heading_speed: float = 0.5,
                 tangential_velocity_std: float = 20.0) -> None:
        super().__init__(tangential_velocity_std)
        self.face = VisibleFace(length, width, heading_speed)
        heading = torch.linspace(0.0, math.pi / 2, 2001, dtype=torch.float64)  # the offset's magnitude over headings
        magnitude = 0.5 * length * width / (width * heading.cos() + length * heading.sin())
        self.offset_variance = float(magnitude.var())

    def _reflection(self, state: Tensor, context: dict) -> Tensor:
        """The state with the visible point in place of the centre."""
        return torch.cat([self.face.h(state, context), state[..., 4:]], -1)

    def h(self, state, context):
        return super().h(self._reflection(state, context), context)

    def jacobian(self, state, context):
        face = self.face.jacobian(state, context)  # [*B, 4, 6]: (p, v) of x
        radar = super().jacobian(self._reflection(state, context), context)[..., :4]  # of (p, v)
        return radar @ face

    def initial_state(self, z, R, context):
        point, cov = super().initial_state(z, R, context)
        centre, cov = self.face.initial_state(point, cov, context)
        dx, dy, _, distance = self._line_of_sight(centre, context[SENSOR_POSE])
        along = torch.stack([dx, dy], -1) / distance[..., None]  # the line of sight
        spread = self.offset_variance * along[..., :, None] * along[..., None, :]
        return centre, cov + torch.nn.functional.pad(spread, (0, 2, 0, 2))

    def extra_repr(self) -> str:
        return f"{self.face.extra_repr()}, tangential_velocity_std={self.tangential_velocity_std:g}"


# The kernels and the whole-sequence form compute the default model (H = [I₄ 0]) and no other.
backends.register(PositionVelocity, ("h", "jacobian", "residual", "initial_state"))

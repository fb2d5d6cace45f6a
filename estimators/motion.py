"""Motion models over the shared 6-D state ``(x, y, vx, vy, ax, ay)``.

Each model gives batched ``F(dt)`` and ``Q(dt)`` for a per-track, per-step ``dt`` tensor of
any shape ``[*B]``, returning ``[*B, 6, 6]``. The noise models are Bar-Shalom's discrete
ones (Bar-Shalom, Li, Kirubarajan 2001, §6.3): the noise is a per-step random
acceleration (CV, CT) or acceleration increment (CA) entering through
``Gamma = [dt²/2, dt, 1]`` per axis, ``Q = std² · Gamma Gammaᵀ``, isotropic in x and y.
In CV and CT the acceleration state is that random acceleration (its mean is the
manoeuvre's own: 0 for CV, the centripetal ``ω × v`` for CT), so all three models describe
the same physical quantities and an IMM can mix them without changing dimension.

Note that the discrete models' noise is per step, not per second: a step twice as long
gets the same acceleration variance.

Example:
    >>> import torch
    >>> from estimators.motion import ConstantAcceleration
    >>> model = ConstantAcceleration(noise_std=2.0)
    >>> F, Q = model(torch.tensor([0.1, 0.2]))
    >>> F.shape, Q.shape
    (torch.Size([2, 6, 6]), torch.Size([2, 6, 6]))
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from estimators import backends
from estimators.config import Configurable


def _per_axis(block: Tensor) -> Tensor:
    """A per-axis block ``[*B, 3, 3]`` over (pos, vel, acc) placed into the 6x6 state once per axis.

    The state interleaves the axes (x, y, vx, vy, ax, ay): entry (i, j) of the block lands at
    (2i + a, 2j + a) for axis a; the axes do not couple (a Kronecker product with I₂).
    """
    eye = torch.eye(2, dtype=block.dtype, device=block.device)
    return (block[..., :, None, :, None] * eye[:, None, :]).flatten(-4, -3).flatten(-2)


def _entries(rows: list, like: Tensor) -> Tensor:
    """A matrix ``[*B, n, m]`` from rows of ``[*B]`` tensors and numbers (broadcast to ``like``)."""
    # Numbers as full_like (an operation, not a tensor constant: torch.export saves programs
    # whose graphs hold operations only).
    return torch.stack([torch.stack([e if isinstance(e, Tensor) else torch.full_like(like, float(e)) for e in row], -1)
                        for row in rows], -2)


def _discrete_noise(dt: Tensor) -> Tensor:
    """``Gamma Gammaᵀ ⊗ I₂`` with ``Gamma = [dt²/2, dt, 1]``: the shape of the discrete noise."""
    gamma = torch.stack([0.5 * dt * dt, dt, torch.ones_like(dt)], -1)
    return _per_axis(gamma.unsqueeze(-1) * gamma.unsqueeze(-2))


class MotionModel(nn.Module, Configurable):
    """Base class: a noise standard deviation, optionally learnable, and ``F``, ``Q`` of ``dt``.

    Args:
        noise_std: standard deviation of the per-step random acceleration (m/s²).
        learnable: if True the noise std is a trainable parameter (kept positive by a log
            parametrisation); otherwise it is frozen.
    """

    def __init__(self, noise_std: float = 1.0, learnable: bool = False) -> None:
        super().__init__()
        if not noise_std > 0 or not math.isfinite(noise_std):
            raise ValueError(f"noise_std must be positive and finite, got {noise_std}")
        # float64 (cast where used), so float64 runs see the configured number exactly.
        self.log_noise_std = nn.Parameter(torch.tensor(math.log(noise_std), dtype=torch.float64), requires_grad=learnable)

    @property
    def noise_std(self) -> Tensor:
        return self.log_noise_std.exp()

    def tensors(self) -> list[Tensor]:
        """The tensors ``F`` and ``Q`` read (one bound in place of a parameter still carries
        its gradient, so the dispatch asks these, not :meth:`parameters`)."""
        return [self.log_noise_std]

    def transition(self, dt: Tensor) -> Tensor:
        """``F(dt)``: ``[*B] -> [*B, 6, 6]``; the one definition of each model's ``F``."""
        raise NotImplementedError

    def process_noise(self, dt: Tensor) -> Tensor:
        """``Q(dt) = std² Gamma Gammaᵀ ⊗ I₂``: ``[*B] -> [*B, 6, 6]``; the std cast to ``dt``'s dtype."""
        return self.noise_std.to(dt.dtype) ** 2 * _discrete_noise(dt)

    # The kernels' code for the model's F (estimators/kernels/filters.cpp); None: no kernel knows it.
    kernel_kind: int | None = None

    def kernel_args(self) -> tuple[int, float, Tensor]:
        """What the kernels need to compute this model's ``F`` and ``Q``: its kind, its turn
        rate (rad/s, 0 for the models without one) and its noise std (detached)."""
        if self.kernel_kind is None:
            raise ValueError(f"{type(self).__name__}: no kernel computes this motion model")
        return self.kernel_kind, float(getattr(self, "turn_rate", 0.0)), self.noise_std.detach()

    def forward(self, dt: Tensor) -> tuple[Tensor, Tensor]:
        return self.transition(dt), self.process_noise(dt)

    def extra_repr(self) -> str:
        return f"noise_std={self.noise_std.item():.4g}, learnable={self.log_noise_std.requires_grad}"


class ConstantVelocity(MotionModel):
    """Constant velocity with discrete white-noise acceleration (DWNA, Bar-Shalom §6.3.2).

    The acceleration state carries the step's random acceleration (mean 0), so
    ``F_aa = 0`` and ``Q`` includes the acceleration row of ``Gamma``.

    Example:
        >>> import torch
        >>> F = ConstantVelocity(noise_std=1.0).transition(torch.tensor(0.5))
        >>> float(F[0, 2]), float(F[4, 4])
        (0.5, 0.0)
    """

    kernel_kind = 0

    def transition(self, dt: Tensor) -> Tensor:
        return _per_axis(_entries([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]], dt))


class ConstantAcceleration(MotionModel):
    """Constant acceleration with a discrete Wiener-process acceleration (Bar-Shalom §6.3.3).

    ``noise_std`` is the standard deviation of the acceleration increment over one step.

    Example:
        >>> import torch
        >>> F = ConstantAcceleration().transition(torch.tensor(2.0))
        >>> float(F[0, 4]), float(F[2, 4])
        (2.0, 2.0)
    """

    kernel_kind = 1

    def transition(self, dt: Tensor) -> Tensor:
        return _per_axis(_entries([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]], dt))


class ConstantTurn(MotionModel):
    """Coordinated turn with known turn rate ω (Bar-Shalom §11.7.1), linear in the state.

    Position and velocity follow the exact rotation of the velocity vector by ``ω·dt``;
    the acceleration state is the centripetal acceleration ``ω × v`` at the end of the step
    plus the random acceleration (DWNA noise as in :class:`ConstantVelocity`). ω > 0 turns
    left (counter-clockwise, y to the left of x).

    Args:
        turn_rate: ω in rad/s (0 reduces to constant velocity).
        noise_std: as in :class:`MotionModel`.
        learnable: as in :class:`MotionModel`.
        learnable_turn_rate: if True ω is a trainable parameter too (a tuned IMM learns the
            traffic's turn rates); otherwise it is frozen.

    Example:
        >>> import math, torch
        >>> F = ConstantTurn(turn_rate=math.pi / 2).transition(torch.tensor(1.0))
        >>> v = F[2:4, 2:4] @ torch.tensor([1.0, 0.0])   # a quarter turn: x-velocity -> y
        >>> [round(float(c), 6) + 0.0 for c in v]
        [0.0, 1.0]
    """

    def __init__(self, turn_rate: float, noise_std: float = 1.0, learnable: bool = False,
                 learnable_turn_rate: bool = False) -> None:
        super().__init__(noise_std=noise_std, learnable=learnable)
        if not math.isfinite(turn_rate):
            raise ValueError(f"turn_rate must be finite, got {turn_rate}")
        self.omega = nn.Parameter(torch.tensor(float(turn_rate), dtype=torch.float64), requires_grad=learnable_turn_rate)

    kernel_kind = 2

    @property
    def turn_rate(self) -> float:
        """ω in rad/s, as a number (the parameter is :attr:`omega`)."""
        return float(self.omega.detach())

    @turn_rate.setter
    def turn_rate(self, value: float) -> None:
        with torch.no_grad():
            self.omega.fill_(float(value))

    def tensors(self) -> list[Tensor]:
        return [self.log_noise_std, self.omega]

    def transition(self, dt: Tensor) -> Tensor:
        w = self.omega.to(dt.dtype)
        angle = w * dt
        sin, cos = torch.sin(angle), torch.cos(angle)
        # sin(ωT)/ω and (1-cos ωT)/ω written with sinc so that ω -> 0 is exact (torch.sinc
        # is the normalised sin(πx)/(πx)).
        sin_over_w = dt * torch.sinc(angle / math.pi)
        one_minus_cos_over_w = dt * torch.sin(0.5 * angle) * torch.sinc(angle / (2 * math.pi))
        # State order (x, y, vx, vy, ax, ay).
        return _entries([
            [1.0, 0.0, sin_over_w, -one_minus_cos_over_w, 0.0, 0.0],
            [0.0, 1.0, one_minus_cos_over_w, sin_over_w, 0.0, 0.0],
            [0.0, 0.0, cos, -sin, 0.0, 0.0],
            [0.0, 0.0, sin, cos, 0.0, 0.0],
            [0.0, 0.0, -w * sin, -w * cos, 0.0, 0.0],  # ax' = -ω vy'
            [0.0, 0.0, w * cos, -w * sin, 0.0, 0.0],  # ay' = +ω vx'
        ], dt)

    def extra_repr(self) -> str:
        learnable = ", learnable_turn_rate=True" if self.omega.requires_grad else ""
        return f"turn_rate={self.turn_rate:.4g}, " + super().extra_repr() + learnable


# The kernels (estimators/kernels/filters.cpp) compute these three models' equations, each
# from its kernel_args().
for _model in (ConstantVelocity, ConstantAcceleration, ConstantTurn):
    backends.register(_model, ("transition", "process_noise", "noise_std"))

"""Training losses: the paper's distance-weighted position MSE and a full-state variant.

The paper (Mehrfard et al. 2024) trains KalmanNet on ``(1/K) Σ_k w(d_k) ‖p_k − p̂_k‖²``:
the squared position error of each step, weighted by the target's distance ``d_k`` from
the ego vehicle, ``w = 1.0`` up to 20 m, ``0.4`` from 120 m, linear in between (far targets
have noisier radar points, so their errors count less). Here the four numbers are
arguments, and two masks make the mean honest on real data:

* ``step_mask [*B, T]`` (optional): which steps are real; padded steps count for nothing,
  neither in the sum nor in the number of steps it is divided by.
* ``target_mask [*B, T, 6]`` (optional): which target components are known; an unknown
  component adds no error. A step with none of the used components known is not counted.

Example:
    >>> import torch
    >>> from estimators.losses import distance_weighted_position_mse
    >>> estimate = torch.zeros(1, 2, 6)
    >>> target = torch.zeros(1, 2, 6); target[..., 0] = 1.0   # 1 m error in x at both steps
    >>> round(distance_weighted_position_mse(estimate, target, torch.tensor([[10.0, 200.0]])).item(), 6)
    0.7
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from estimators import keys

NEAR_RANGE, FAR_RANGE = 20.0, 120.0  # metres (the paper)
NEAR_WEIGHT, FAR_WEIGHT = 1.0, 0.4


def distance_weight(
    target_range: Tensor,
    near_range: float = NEAR_RANGE,
    far_range: float = FAR_RANGE,
    near_weight: float = NEAR_WEIGHT,
    far_weight: float = FAR_WEIGHT,
) -> Tensor:
    """``w(d)``: ``near_weight`` up to ``near_range``, ``far_weight`` from ``far_range``, linear between."""
    if not far_range > near_range:
        raise ValueError(f"far_range ({far_range}) must exceed near_range ({near_range})")
    fraction = ((target_range - near_range) / (far_range - near_range)).clamp(0.0, 1.0)
    return near_weight + (far_weight - near_weight) * fraction


def _check(name, value: Tensor, shape: tuple, dtype_kind: str) -> None:
    if tuple(value.shape) != tuple(shape):
        raise ValueError(f"key {name!r}: shape {tuple(value.shape)}, expected {tuple(shape)}")
    if dtype_kind == "bool" and value.dtype != torch.bool:
        raise ValueError(f"key {name!r}: dtype {value.dtype}, expected torch.bool")
    if dtype_kind == "float" and not value.is_floating_point():
        raise ValueError(f"key {name!r}: dtype {value.dtype}, expected a floating dtype")


def distance_weighted_mse(
    estimate: Tensor,
    target: Tensor,
    target_range: Tensor,
    components: Sequence[int] | slice = keys.POSITION,
    component_weights: Tensor | Sequence[float] | None = None,
    target_mask: Tensor | None = None,
    step_mask: Tensor | None = None,
    reduction: str = "mean",
    near_range: float = NEAR_RANGE,
    far_range: float = FAR_RANGE,
    near_weight: float = NEAR_WEIGHT,
    far_weight: float = FAR_WEIGHT,
) -> Tensor:
    """``Σ_k w(d_k) Σ_c λ_c (x_kc − x̂_kc)² / #counted steps`` over the chosen state components.

    Args:
        estimate, target: ``[*B, T, 6]`` (any leading dims; the last is the state).
        target_range: ``[*B, T]`` distance ego → object for the weight.
        components: which state components enter (default position, x and y).
        component_weights: optional ``λ_c`` per chosen component (default 1): a full-state
            loss mixes metres, m/s and m/s², so the caller says how they trade off.
        target_mask: ``[*B, T, 6]`` bool, which target components are known.
        step_mask: ``[*B, T]`` bool, which steps are real (padding False).
        reduction: ``"mean"`` (over counted steps), ``"sum"``, or ``"none"`` (the weighted
            per-step error ``[*B, T]``, zero where not counted).
        near_range, far_range, near_weight, far_weight: the weight's four numbers.

    Returns:
        The loss; a mean over no counted step is 0 (and keeps the graph), not NaN.
    """
    _check("estimate", estimate, target.shape, "float")
    _check(keys.TARGET_RANGE, target_range, target.shape[:-1], "float")
    if target_mask is not None:
        _check(keys.TARGET_MASK, target_mask, target.shape, "bool")
    if step_mask is not None:
        _check("step_mask", step_mask, target.shape[:-1], "bool")
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
    error = (target - estimate)[..., components]
    known = torch.ones_like(error, dtype=torch.bool) if target_mask is None else target_mask[..., components]
    if step_mask is not None:
        known = known & step_mask[..., None]
    # where, not multiply, and before squaring: an unknown or padded target may be NaN,
    # and NaN * 0 is NaN (in the backward pass too).
    squared = torch.where(known, error, torch.zeros_like(error)).square()
    if component_weights is not None:
        lam = torch.as_tensor(component_weights, dtype=squared.dtype, device=squared.device)
        if lam.shape != squared.shape[-1:]:
            raise ValueError(f"component_weights: {tuple(lam.shape)} values for {squared.shape[-1]} components")
        squared = squared * lam
    counted = known.any(-1)
    weight = distance_weight(torch.nan_to_num(target_range), near_range, far_range, near_weight, far_weight)
    per_step = torch.where(counted, weight * squared.sum(-1), torch.zeros_like(weight))
    if reduction == "none":
        return per_step
    if reduction == "sum":
        return per_step.sum()
    return per_step.sum() / counted.sum().clamp_min(1)


def distance_weighted_position_mse(estimate, target, target_range, target_mask=None, step_mask=None, **kwargs) -> Tensor:
    """The paper's loss: :func:`distance_weighted_mse` on position (x, y)."""
    return distance_weighted_mse(estimate, target, target_range, keys.POSITION, None, target_mask, step_mask, **kwargs)


def distance_weighted_state_mse(estimate, target, target_range, component_weights=None, target_mask=None, step_mask=None, **kwargs) -> Tensor:
    """The full-state variant: all six components, optionally weighted per component."""
    return distance_weighted_mse(estimate, target, target_range, slice(0, keys.STATE_DIM), component_weights, target_mask, step_mask, **kwargs)


class DistanceWeightedLoss(nn.Module):
    """The loss on schema tensordicts: ``("posterior", "state")`` against ``("target", ...)``.

    Args:
        full_state: use all six components (with ``component_weights``) instead of position.
        component_weights: per-component weights for the full-state variant.
        step_mask_key: optional key of a ``[*B, T]`` bool mask of real steps.
        near_range, far_range, near_weight, far_weight: the weight's four numbers.

    Example:
        >>> from estimators import KalmanFilter, rollout
        >>> from estimators.testing import random_sequence
        >>> seq = random_sequence(batch=2, steps=5)
        >>> loss = DistanceWeightedLoss()(rollout(KalmanFilter(), seq).update(seq.select("target")))
        >>> loss.ndim
        0
    """

    def __init__(
        self,
        full_state: bool = False,
        component_weights: Sequence[float] | None = None,
        step_mask_key=None,
        near_range: float = NEAR_RANGE,
        far_range: float = FAR_RANGE,
        near_weight: float = NEAR_WEIGHT,
        far_weight: float = FAR_WEIGHT,
    ) -> None:
        super().__init__()
        if component_weights is not None and not full_state:
            raise ValueError("component_weights only apply to the full-state loss (full_state=True)")
        distance_weight(torch.tensor(0.0), near_range, far_range, near_weight, far_weight)  # checks the numbers
        self.components = slice(0, keys.STATE_DIM) if full_state else keys.POSITION
        self.component_weights = None if component_weights is None else list(component_weights)
        self.step_mask_key = step_mask_key
        self.weights = dict(near_range=near_range, far_range=far_range, near_weight=near_weight, far_weight=far_weight)

    # The estimator outputs the loss reads (the trainer asks the estimator for these only).
    estimate_keys = (keys.POSTERIOR_STATE,)

    def forward(self, tensordict: TensorDictBase) -> Tensor:
        needed = (keys.POSTERIOR_STATE, keys.TARGET_STATE, keys.TARGET_RANGE)
        for key in needed + ((self.step_mask_key,) if self.step_mask_key is not None else ()):
            if tensordict.get(key, None) is None:
                raise ValueError(f"key {key!r}: missing; the loss needs {list(needed)}")
        return distance_weighted_mse(
            tensordict.get(keys.POSTERIOR_STATE),
            tensordict.get(keys.TARGET_STATE),
            tensordict.get(keys.TARGET_RANGE),
            self.components,
            self.component_weights,
            tensordict.get(keys.TARGET_MASK, None),
            None if self.step_mask_key is None else tensordict.get(self.step_mask_key),
            **self.weights,
        )


class InnovationLoss(nn.Module):
    """A loss from the measurements alone: the negative log-likelihood of each step's points
    under the filter's own prediction of them, ``−Σ_points log N(ν; 0, S)`` (the sequential
    updates' terms multiply to the step's predictive density), averaged over the steps that
    have a prior (a track's first step is its start, and padding counts for nothing).

    Minimising it is maximum likelihood of the filter's parameters (the process noise, the
    IMM's transitions and turn rates) from the measurements: no object state is needed, so a
    filter trains on data without ground truth (real RadarScenes has none). It needs the
    filter's innovation covariance: a Kalman filter or an IMM, not KalmanNet (whose
    covariance is implied by its gain).

    Args:
        step_mask_key: key of a ``[*B, T]`` bool mask of real steps (None: every step is real).

    Example:
        >>> from estimators import KalmanFilter, rollout
        >>> from estimators.testing import random_sequence
        >>> seq = random_sequence(batch=2, steps=5)
        >>> out = rollout(KalmanFilter(), seq, out_keys=InnovationLoss.estimate_keys)
        >>> InnovationLoss()(out.update(seq.select("is_init"))).ndim
        0
    """

    estimate_keys = (keys.INNOVATION_LOG_LIKELIHOOD,)

    def __init__(self, step_mask_key=keys.STEP_MASK) -> None:
        super().__init__()
        self.step_mask_key = step_mask_key

    @staticmethod
    def check_estimator(estimator) -> None:
        """A clear error for an estimator this loss cannot train: only a Kalman filter (or
        its unscented form) and an IMM predict their measurements with a density. KalmanNet's
        innovation covariance is implied by its learned gain and absent where the gain implies
        none (those points would cost nothing, which a learned gain would learn to exploit)."""
        from estimators.imm import IMM
        from estimators.kalman import KalmanFilter

        if not isinstance(estimator, (KalmanFilter, IMM)):
            raise ValueError(f"InnovationLoss: {type(estimator).__name__} has no predictive density of its measurements "
                             "to train on (a KalmanFilter or an IMM has); train it with DistanceWeightedLoss on the "
                             "target states")

    def forward(self, tensordict: TensorDictBase) -> Tensor:
        log_likelihood = tensordict.get(keys.INNOVATION_LOG_LIKELIHOOD, None)
        if log_likelihood is None:
            raise ValueError(f"key {keys.INNOVATION_LOG_LIKELIHOOD!r}: missing; the innovation loss needs the filter's "
                             "predictive density of its measurements (a KalmanFilter or an IMM writes it)")
        starts = tensordict.get(keys.IS_INIT, None)
        if starts is None:
            raise ValueError(f"key {keys.IS_INIT!r}: missing; the innovation loss leaves each track's start out")
        counted = ~starts[..., 0]
        if self.step_mask_key is not None and tensordict.get(self.step_mask_key, None) is not None:
            counted = counted & tensordict.get(self.step_mask_key)
        per_step = log_likelihood.sum(-1)
        return -(torch.where(counted, per_step, 0.0)).sum() / counted.sum().clamp_min(1)

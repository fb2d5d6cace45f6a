"""Training robustness for learned estimators: finite-loss guard, gradient clipping, truncated BPTT.

KalmanNet's users report NaNs, seed sensitivity and divergence (docs/design.md, "KalmanNet
facts"). The causes are a recurrence trained through every step of a long sequence and
gains that, early in training, can amplify the state without bound. The remedies here:

* :func:`guarded_step`: skip an optimiser step whose loss or gradient is not finite (and
  say so), instead of writing NaN into every parameter;
* gradient-norm clipping inside it (:func:`clip_gradients`);
* :func:`truncated_windows`: backpropagate through windows of ``window`` steps, carrying
  the state forward detached, for sequences too long to backpropagate through whole.

Input scaling is the estimator's own business: see ``KalmanNet(state_scale=...)``.

Example:
    >>> import torch
    >>> model = torch.nn.Linear(2, 1)
    >>> optimiser = torch.optim.SGD(model.parameters(), lr=0.1)
    >>> loss = model(torch.ones(1, 2)).sum() * float("nan")
    >>> guarded_step(loss, optimiser, model.parameters(), max_norm=1.0).stepped
    False
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torch import Tensor

from estimators.base import Estimator
from estimators.rollout import rollout


def is_finite(loss: Tensor) -> bool:
    """True when every entry of ``loss`` is finite (one host sync)."""
    return bool(torch.isfinite(loss.detach()).all())


def clip_gradients(parameters: Iterable[Tensor], max_norm: float) -> float:
    """Scale gradients to total 2-norm at most ``max_norm``; return the norm before clipping.

    A non-finite norm is returned as is (the caller skips the step); nothing is scaled.
    """
    if not max_norm > 0:
        raise ValueError(f"max_norm must be positive, got {max_norm}")
    return float(torch.nn.utils.clip_grad_norm_(list(parameters), max_norm, error_if_nonfinite=False))


class StepReport(NamedTuple):
    """What :func:`guarded_step` did: ``stepped``, the loss, and the gradient norm (NaN if not computed)."""

    stepped: bool
    loss: float
    grad_norm: float


def guarded_step(loss: Tensor, optimiser: torch.optim.Optimizer, parameters: Iterable[Tensor], max_norm: float | None = 1.0) -> StepReport:
    """``backward``, clip, ``step`` and ``zero_grad``, unless the loss or gradient is not finite.

    A non-finite loss is not backpropagated; a non-finite gradient norm skips the step.
    Either way the gradients are cleared, so one bad batch cannot poison the next.

    Args:
        loss: scalar loss with a graph.
        optimiser: the optimiser of ``parameters``.
        parameters: the parameters to clip.
        max_norm: gradient-norm bound (None: no clipping, only the finiteness checks).
    """
    parameters = [p for p in parameters if p.requires_grad]
    value = float(loss.detach())
    if not math.isfinite(value):
        optimiser.zero_grad(set_to_none=True)
        return StepReport(False, value, math.nan)
    loss.backward()
    if max_norm is None:
        norm = float(torch.linalg.vector_norm(torch.stack([p.grad.detach().norm() for p in parameters if p.grad is not None])))
    else:
        norm = clip_gradients(parameters, max_norm)
    stepped = math.isfinite(norm)
    if stepped:
        optimiser.step()
    optimiser.zero_grad(set_to_none=True)
    return StepReport(stepped, value, norm)


def truncated_windows(estimator: Estimator, sequence: TensorDictBase, window: int) -> Iterator[tuple[TensorDictBase, TensorDictBase]]:
    """Run ``estimator`` over ``sequence`` in windows of ``window`` steps, detaching between them.

    Yields ``(inputs, outputs)`` per window (``[*B, w]`` each, ``w <= window``): compute the
    window's loss from them and backpropagate before asking for the next window. The state
    crossing a window boundary is detached, so gradients stop there (truncated
    backpropagation through time) while the filtering itself is exactly the full run's.

    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    steps = sequence.batch_size[-1]
    state = None
    for start in range(0, steps, window):
        inputs = sequence[..., start : start + window]
        outputs = rollout(estimator, inputs, state)
        yield inputs, outputs
        state = outputs[..., -1].select(*estimator.state_keys).detach()

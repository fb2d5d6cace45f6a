"""KalmanNet's CPU kernels (``estimators/kernels/kalmannet*.cpp``): inference and training.

Registered as operators by ``ops.cpp`` and built with the filters' kernels by
:mod:`estimators.ops` (same conditions, same switches). :func:`run_kalmannet` runs
KalmanNet's whole recurrence over ``[N, T]`` sequences (``kalmanbench::kalmannet``),
optionally with the covariances its gains imply; :func:`train_kalmannet` is the same forward
(``kalmanbench::kalmannet_train``, which also records a training tape) with its autograd
formula registered here: the adjoint recurrence (``kalmanbench::kalmannet_backward``) gives
the gradients of the gain network's weights. :class:`~estimators.KalmanNet` chooses between
them and its torch path; the tests compare every output and every gradient with the torch
path, and ``torch.library.opcheck`` checks the operators.

Example:
    >>> from estimators.ops import kalmannet as ops_kalmannet
    >>> len(ops_kalmannet.KALMANNET_STATE)
    8
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from estimators.ops import library
from estimators import keys

# The gain network's weights in the operators' order (enum KbWeight in kernels.h): (module
# path, attribute). The operators check each one's shape.
_KALMANNET_WEIGHTS = tuple(
    (block, name)
    for group in (
        [("fc5.0", "weight"), ("fc5.0", "bias")],
        [("gru_q", n) for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")],
        [("fc6.0", "weight"), ("fc6.0", "bias")],
        [("gru_sigma", n) for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")],
        [("fc1.0", "weight"), ("fc1.0", "bias"), ("fc7.0", "weight"), ("fc7.0", "bias")],
        [("gru_s", n) for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")],
        [("fc2.0", "weight"), ("fc2.0", "bias"), ("fc2.2", "weight"), ("fc2.2", "bias")],
        [("fc3.0", "weight"), ("fc3.0", "bias"), ("fc4.0", "weight"), ("fc4.0", "bias")],
    )
    for block, name in group
)
_TRANSPOSED = ("fc2.2", "weight")  # given to the kernels transposed, [fc2_hidden, 24]
# KalmanNet's recurrent state in the operators' order (enum KbState), with each entry's size.
KALMANNET_STATE = {
    keys.POSTERIOR_STATE: 6, keys.KALMANNET_HIDDEN_Q: 36, keys.KALMANNET_HIDDEN_SIGMA: 36, keys.KALMANNET_HIDDEN_S: 16,
    keys.KALMANNET_LAST_POSTERIOR: 6, keys.KALMANNET_PREVIOUS_POSTERIOR: 6, keys.KALMANNET_LAST_PRIOR: 6,
    keys.KALMANNET_LAST_MEASUREMENT: 4,
}
# What the forward operators return, in order (the training one then adds its tape).
_SEQUENCE_OUTPUTS = (keys.PRIOR_STATE, *KALMANNET_STATE, "gains", "residuals")
_COVARIANCE_OUTPUTS = (keys.PRIOR_COVARIANCE, keys.POSTERIOR_COVARIANCE, keys.INNOVATION_COVARIANCE,
                       keys.INNOVATION_LOG_LIKELIHOOD, keys.KALMANNET_COVARIANCE_VALID, keys.KALMANNET_INNOVATION_VALID)


def _weights(network, detach: bool = True) -> list[Tensor]:
    """The network's parameters in the operators' order (FC2's output weight transposed)."""
    parameters = dict(network.named_parameters())
    weights = []
    for block, name in _KALMANNET_WEIGHTS:
        weight = parameters[f"{block}.{name}"]
        weight = weight.detach() if detach else weight
        weights.append((weight.t() if (block, name) == _TRANSPOSED else weight).contiguous())
    return weights


def _sequence_inputs(network, initial_hidden, state_scale, z, updates, transition, is_init, init_state, state: dict,
                     detach: bool = True) -> list:
    """The arguments the forward operators share, in the computation dtype and contiguous."""
    n, dtype = z.shape[0], z.dtype
    as_input = lambda t: None if t is None else t.to(dtype if t.is_floating_point() else t.dtype).contiguous()
    state_in = [state[k].reshape(n, d).to(dtype).contiguous() for k, d in KALMANNET_STATE.items()] if state else []
    return [_weights(network, detach), *(as_input(t) for t in initial_hidden), as_input(state_scale), as_input(z),
            as_input(updates), as_input(transition), as_input(is_init), as_input(init_state), state_in]


def run_kalmannet(
    network,
    initial_hidden: tuple[Tensor, Tensor, Tensor],
    state_scale: Tensor | None,
    z: Tensor,
    updates: Tensor,
    transition: Tensor,
    is_init: Tensor,
    init_state: Tensor,
    state: dict,
    R: Tensor | None = None,
    init_cov: Tensor | None = None,
    tape: Tensor | None = None,
) -> dict:
    """KalmanNet's recurrence over whole sequences on the kernel (no gradient; see
    :func:`train_kalmannet` for one).

    Args:
        network: the :class:`~estimators.gain_network.GainNetwork`, weights in ``z``'s dtype.
        initial_hidden: ``vec(Q₀)``, ``vec(Σ₀)``, ``vec(S₀)``.
        state_scale: the network's units (6) or None.
        z, updates, transition, is_init, init_state: ``[N, T, P, 4]``, ``[N, T, P]`` (which
            points update), ``[N, T, 6, 6]``, ``[N, T]``, ``[N, T, 6]``.
        state: the state to continue from (:data:`KALMANNET_STATE` keys, ``[N, d]``), or empty
            where every track starts at the first step.
        R, init_cov: ``[N, T, P, 4, 4]`` and the restart covariances ``[N, T, 6, 6]``: with
            them, the covariances the gains imply are computed too.
        tape: ``[rows, T·P·N_pad]`` (:func:`_tape_layout`) to record what the backward needs.

    Returns:
        ``[N, T, ...]``: every state key, the prior state, ``"gains"`` ``[N, T, P, 6, 4]`` and
        ``"residuals"`` ``[N, T, P, 4]`` (zero where a point does not update), as
        ``KalmanNet._recurrence`` gives them step by step; with ``R``, the keys of
        ``KalmanNet._covariance_outputs`` except the known-entries mask and the gain.
    """
    outputs = torch.ops.kalmanbench.kalmannet(
        *_sequence_inputs(network, initial_hidden, state_scale, z, updates, transition, is_init, init_state, state),
        None if R is None else R.to(z.dtype).contiguous(), None if init_cov is None else init_cov.to(z.dtype).contiguous())
    return dict(zip((*_SEQUENCE_OUTPUTS, *_COVARIANCE_OUTPUTS), outputs))


def train_kalmannet(network, initial_hidden, state_scale, z, updates, transition, is_init, init_state, state: dict) -> dict:
    """:func:`run_kalmannet` (without covariances) differentiable in the network's weights.

    The forward records each layer's inputs and activations on a tape; the backward runs the
    adjoint recurrence on the kernel, writing every layer's deltas to the tape (FC2's weight
    gradients it accumulates itself, recomputing FC2's hidden layer), and then takes each
    other weight's gradient as one product ``delta Xᵀ`` over all steps, points and tracks. No
    gradient flows to the inputs (the caller checks that none needs one).
    """
    outputs = torch.ops.kalmanbench.kalmannet_train(
        *_sequence_inputs(network, initial_hidden, state_scale, z, updates, transition, is_init, init_state, state, detach=False))
    return dict(zip(_SEQUENCE_OUTPUTS, outputs))  # the tape, last, stays with autograd


def _setup_context(ctx, inputs, output) -> None:
    weights, _, _, _, state_scale, z, updates, transition, is_init, _, state = inputs
    ctx.inputs = dict(state_scale=state_scale, z=z, updates=updates, transition=transition, is_init=is_init,
                      has_state=bool(state))
    ctx.gain, ctx.residual, ctx.tape = output[-3], output[-2], output[-1]
    ctx.save_for_backward(*weights)  # for autograd's check that no weight changed in place before backward
    ctx.mark_non_differentiable(output[1 + list(KALMANNET_STATE).index(keys.KALMANNET_LAST_MEASUREMENT)], output[-1])


def _backward(ctx, grads):
    if ctx.tape is None:
        raise RuntimeError("KalmanNet's training kernel supports one backward per forward (its tape is then released); "
                           "for retain_graph=True use KalmanNet(native=False)")
    weights = [w.detach() for w in ctx.saved_tensors]  # raises if a weight was modified in place since the forward
    grad = dict(zip(_SEQUENCE_OUTPUTS, grads))
    dtype = ctx.inputs["z"].dtype
    as_input = lambda t: None if t is None else t.to(dtype).contiguous()
    weight_grads = torch.ops.kalmanbench.kalmannet_backward(
        weights, ctx.inputs["state_scale"], ctx.inputs["z"], ctx.inputs["updates"], ctx.inputs["transition"],
        ctx.inputs["is_init"], ctx.inputs["has_state"], ctx.gain, ctx.residual, ctx.tape, as_input(grad[keys.PRIOR_STATE]),
        as_input(grad["gains"]), as_input(grad["residuals"]), [as_input(grad[k]) for k in KALMANNET_STATE])
    ctx.tape = ctx.gain = ctx.residual = None  # the tape goes back to the pool
    state_grads = [None] * (len(KALMANNET_STATE) if ctx.inputs["has_state"] else 0)  # no gradient reaches the inputs
    return list(weight_grads), None, None, None, None, None, None, None, None, None, state_grads


@lru_cache(maxsize=1)  # once per process
def register() -> None:
    """The fake implementations of the KalmanNet operators and the training operator's
    autograd formula (called by :mod:`estimators.ops` once the library is loaded)."""

    def outputs(z, covariances: bool) -> list[Tensor]:
        n, steps, points = z.shape[:3]
        new = lambda *shape, dtype=z.dtype: z.new_empty((n, steps, *shape), dtype=dtype)
        out = [new(6), *(new(d) for d in KALMANNET_STATE.values()), new(points, 6, 4), new(points, 4)]
        if covariances:
            out += [new(6, 6), new(6, 6), new(points, 4, 4), new(points), new(dtype=torch.bool), new(points, dtype=torch.bool)]
        return out

    @torch.library.register_fake("kalmanbench::kalmannet")
    def _(weights, initial_q, initial_sigma, initial_s, state_scale, z, updates, transition, is_init, init_state, state, R, init_cov):
        return outputs(z, R is not None)

    @torch.library.register_fake("kalmanbench::kalmannet_train")
    def _(weights, initial_q, initial_sigma, initial_s, state_scale, z, updates, transition, is_init, init_state, state):
        n, steps, points = z.shape[:3]
        shape = torch.ops.kalmanbench.tape_shape(n, steps, points, weights[0].shape[0] // 6, z.dtype == torch.float64)
        return [*outputs(z, False), z.new_empty(shape)]

    @torch.library.register_fake("kalmanbench::kalmannet_backward")
    def _(weights, state_scale, z, updates, transition, is_init, has_state, gain, residual, tape, grad_prior, grad_gain,
          grad_residual, grad_state):
        return [torch.empty_like(w) for w in weights]

    torch.library.register_autograd("kalmanbench::kalmannet_train", _backward, setup_context=_setup_context)


library.on_load(register)

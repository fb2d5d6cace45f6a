"""The IMM's whole-sequence recursion as a differentiable operator (``kalmanbench::imm_recursion``,
``estimators/kernels/recursion.cpp``); a Kalman filter runs on it as an IMM of one mode.

What :func:`estimators.dense.recursion` computes in torch (the reference: mixing, prediction,
one update with the step's fused points, the mode probabilities), in float64, one track at a
time. Its autograd formula, registered here, is the operator ``imm_recursion_backward``: the
adjoint recursion, run backwards over each track, recomputing each step's mixture and
update from the forward's outputs, gives the gradients of the Markov matrix, the start
probabilities, the fused measurement, the start estimates, the process noise, the carried
state and, where asked (a learnable turn rate), the transition matrices. The tests compare
every output and every gradient with the torch recursion, and ``torch.library.opcheck``
checks the operator.

Example:
    >>> from estimators.ops import recursion as ops_recursion
    >>> ops_recursion.OUTPUTS[:3]
    ('c_bar', 'prior_states', 'prior_covs')
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from estimators.ops import library
from estimators.equations import Unfactorable

# The operator's outputs, in order, as estimators.dense names the recursion's stacked values.
OUTPUTS = ("c_bar", "prior_states", "prior_covs", "probs", "states", "covs")


def recursion(transition_matrix: Tensor, initial_probabilities: Tensor, z: Tensor, R: Tensor, valid: Tensor, is_init: Tensor,
              init_state: Tensor, init_cov: Tensor, transition: Tensor, process_noise: Tensor,
              carry: tuple[Tensor, Tensor, Tensor] | None = None) -> dict[str, Tensor]:
    """The recursion on the operator, its inputs and outputs as :func:`estimators.dense.recursion`'s
    (computed in float64; the outputs float64).

    Raises:
        Unfactorable: where an innovation covariance is not positive definite.
    """
    as_input = lambda t: t.to(torch.float64).contiguous() if t.is_floating_point() else t.contiguous()  # noqa: E731
    carried = [None] * 3 if carry is None else [as_input(t) for t in carry]
    *outputs, failed = torch.ops.kalmanbench.imm_recursion(
        *(as_input(t) for t in (transition_matrix, initial_probabilities, z, R, valid, is_init, init_state, init_cov,
                                transition, process_noise)), *carried)
    if int(failed) > 0:
        raise Unfactorable("innovation covariance not positive definite")
    return dict(zip(OUTPUTS, outputs))


def _setup_context(ctx, inputs, output) -> None:
    ctx.has_carry = inputs[-1] is not None
    ctx.save_for_backward(*inputs[:10], *(inputs[10:] if ctx.has_carry else ()), *output[:6])
    ctx.mark_non_differentiable(output[6])


def _backward(ctx, grads):
    saved = ctx.saved_tensors
    inputs, outputs = list(saved[:10]), list(saved[-6:])
    carry = list(saved[10:13]) if ctx.has_carry else [None] * 3
    with_F = ctx.needs_input_grad[8]  # a learnable F (a turn rate): its gradient costs each step's mixed covariance again
    gradients = torch.ops.kalmanbench.imm_recursion_backward(
        *inputs, *carry, outputs, [None if g is None else g.contiguous() for g in grads[:6]], with_F)
    g_F = gradients.pop() if with_F else None
    g_transition, g_initial, g_z, g_R, g_init_state, g_init_cov, g_Q, *g_carry = gradients
    return (g_transition, g_initial, g_z, g_R, None, None, g_init_state, g_init_cov, g_F, g_Q,
            *(g_carry if ctx.has_carry else [None] * 3))


@lru_cache(maxsize=1)  # once per process
def register() -> None:
    """The operators' fake implementations and the forward's autograd formula (called by
    :mod:`estimators.ops` once the library is loaded)."""

    @torch.library.register_fake("kalmanbench::imm_recursion")
    def _(transition_matrix, initial_probabilities, z, R, valid, is_init, init_state, init_cov, F, Q, carry_prob,
          carry_state, carry_cov):
        n, steps, r = z.shape[0], z.shape[1], transition_matrix.shape[0]
        new = lambda *shape: z.new_empty((n, steps, r, *shape))  # noqa: E731
        return [new(), new(6), new(6, 6), new(), new(6), new(6, 6), z.new_empty((), dtype=torch.int64)]

    @torch.library.register_fake("kalmanbench::imm_recursion_backward")
    def _(transition_matrix, initial_probabilities, z, R, valid, is_init, init_state, init_cov, F, Q, carry_prob,
          carry_state, carry_cov, outputs, grads, with_F):
        out = [torch.empty_like(t) for t in (transition_matrix, initial_probabilities, z, R, init_state, init_cov, Q)]
        out += [] if carry_prob is None else [torch.empty_like(t) for t in (carry_prob, carry_state, carry_cov)]
        return out + ([torch.empty_like(F)] if with_F else [])

    torch.library.register_autograd("kalmanbench::imm_recursion", _backward, setup_context=_setup_context)


library.on_load(register)

"""Which code runs: decided here, and only here, from what an estimator's class declares, the
inputs' dtype and device, and whether gradients are wanted.

A step (``forward``; each step of a step-by-step rollout), :func:`step_path`:

* ``"native"``: the fused CPU kernel (``torch.ops.kalmanbench.filter_step``, ``kalmannet``);
* ``"compiled"``: the torch step under :func:`torch.compile` (``compile=True``);
* ``"eager"``: the torch step, the equations of :mod:`estimators.equations` (any device).

A sequence (``rollout``), :func:`sequence_path`:

* ``"sequence-kernel"``: the whole sequence on a kernel, no gradient (``filter_sequence``,
  ``kalmannet``);
* ``"training-kernel"``: KalmanNet's training kernel (gradients of its weights only);
* ``"recursion-operator"`` / ``"recursion"``: the whole-sequence form of :mod:`estimators.dense`,
  its recursion on the C++ operator (``imm_recursion``, with its adjoint) or in torch;
* ``"steps"``: the steps one by one, each on its :func:`step_path`.

What a class declares: ``step_kernel``, ``sequence_kernel``, ``training_kernel`` (which
kernels exist for it; ``native_step``, ``native_sequence`` run them), ``kernel_components()``
(the models whose equations its kernels also compute, and the tensors its step reads beyond its
parameters; None: no kernel or whole-sequence form computes this configuration),
``whole_sequence_class`` (the class whose equations its ``differentiable_sequence`` computes)
and ``known_input`` (a control input the recursion operator does not take). A kernel, and the whole-sequence form, compute the equations of one class: each
such class is registered (:func:`register`, kept in :mod:`estimators.registry`) with the
methods that hold those equations, and an object is served by the nearest registered class in
its method resolution order whose equation methods it has not overridden: a subclass that
adds logging keeps the kernel, a subclass that overrides ``step`` takes the torch step, and a
subclass whose override is equivalent joins with :func:`register`.

Example:
    >>> from estimators import KalmanFilter, backends
    >>> class LoggingKalmanFilter(KalmanFilter):
    ...     pass
    >>> backends.implementation(LoggingKalmanFilter()) is KalmanFilter
    True
    >>> backends.step_path(LoggingKalmanFilter(native=False), [])
    'eager'
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch import Tensor

from estimators.ops import library
# The registry lives below this module and the operators' loader; its names are this module's too.
from estimators.registry import _REGISTRY, implementation, implementation_class, register  # noqa: F401

EAGER, COMPILED, NATIVE = "eager", "compiled", "native"
BACKENDS = (EAGER, COMPILED, NATIVE)


def needs_gradient(tensors: Iterable[Tensor], parameters: Iterable[Tensor] = ()) -> bool:
    """Whether autograd would record anything computed from ``tensors`` and ``parameters``."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in (*tensors, *parameters))


def kernel_accepts(tensors: Sequence[Tensor]) -> bool:
    """Whether the kernels can read these tensors: on the CPU, one float dtype (float32 or
    float64), not empty, not fake (tracing), and the kernels built."""
    if not tensors or tensors[0].dtype not in (torch.float32, torch.float64) or tensors[0].numel() == 0:
        return False
    dtype = tensors[0].dtype
    if any(t.device.type != "cpu" or (t.is_floating_point() and t.dtype != dtype) for t in tensors):
        return False
    if any(isinstance(t, torch._subclasses.FakeTensor) for t in tensors) or torch.compiler.is_compiling():
        return False  # tracing takes the reference, which torch.compile and torch.export see through
    return library.available()


def native_serves(estimator, tensors: Sequence[Tensor], training: bool = False) -> bool:
    """Whether ``estimator``'s kernel runs this call.

    Args:
        estimator: its ``native`` flag, its class by :func:`implementation`, and its
            ``kernel_components()``: the objects whose equations the kernel also computes
            (motion, measurement, gain network; each must have a registered implementation)
            and the tensors the step reads beyond ``estimator.parameters()`` (a noise std
            bound as a plain tensor still carries its gradient), or None where no kernel
            computes this configuration (a measurement model or update it does not know).
        tensors: the call's inputs and state.
        training: the call wants gradients of the estimator's parameters (only KalmanNet's
            training kernel gives them); otherwise nothing may need a gradient.
    """
    declared = estimator.kernel_components() if estimator.native else None
    if declared is None or implementation(estimator) is None:
        return False
    components, parameters = declared
    if any(implementation(c) is None for c in components):
        return False
    if training:
        if needs_gradient(tensors):
            return False  # the training kernel differentiates the weights only
    elif needs_gradient(tensors, (*estimator.parameters(), *parameters)):
        return False
    return kernel_accepts(tensors)


def whole_sequence_serves(estimator) -> bool:
    """Whether ``estimator``'s whole-sequence form computes its equations: it declares one
    (``whole_sequence_class``), is that class or served by its registered equations, is not
    compiled, and its configuration is one the form computes (``fast_paths_apply()``: the
    default measurement model, linear updates)."""
    form = getattr(estimator, "whole_sequence_class", None)
    if form is None or estimator.compile or not estimator.fast_paths_apply():
        return False
    return type(estimator) is form or implementation(estimator) is form


def step_path(estimator, tensors: Sequence[Tensor]) -> str:
    """Which of :data:`BACKENDS` runs ``estimator``'s step on these inputs and state."""
    if getattr(estimator, "step_kernel", False) and native_serves(estimator, tensors):
        return NATIVE
    return COMPILED if estimator.compile else EAGER


SEQUENCE_KERNEL, TRAINING_KERNEL, RECURSION_OPERATOR, RECURSION, STEPS = (
    "sequence-kernel", "training-kernel", "recursion-operator", "recursion", "steps")


def sequence_path(estimator, tensors: Sequence[Tensor], covariances: bool = True) -> str:
    """Which path runs ``estimator`` over a whole sequence (``tensors``: its flat inputs and
    carried state; ``covariances``: whether outputs that only the inference kernel gives are
    wanted). Without gradients of the parameters: a sequence kernel, else the whole-sequence
    form, else the steps; with them: KalmanNet's training kernel, else the whole-sequence form
    (differentiable), else the steps."""
    declared = estimator.kernel_components()
    gradients = needs_gradient((), (*estimator.parameters(), *(declared[1] if declared else ())))
    sequence_kernel = getattr(estimator, "sequence_kernel", False) and not estimator.extra_in_keys
    if not gradients and sequence_kernel and native_serves(estimator, tensors):
        return SEQUENCE_KERNEL
    if gradients and not covariances and getattr(estimator, "training_kernel", False) and native_serves(
            estimator, tensors, training=True):
        return TRAINING_KERNEL
    if whole_sequence_serves(estimator):
        # The operator: at most MAX_MODELS modes and no known input (its adjoint gives the
        # gradients of F and Q, so of dt and the turn rates, through the torch that builds them).
        operator = (estimator.native and len(getattr(estimator, "models", ((),))) <= library.MAX_MODELS
                    and not getattr(estimator, "known_input", False) and kernel_accepts(tensors))
        return RECURSION_OPERATOR if operator else RECURSION
    return STEPS


"""Which implementation runs an estimator: decided here, in one place, in three words.

* ``"eager"``: the torch reference, step by step (any device, differentiable);
* ``"compiled"``: the same torch code under :func:`torch.compile` (``compile=True``);
* ``"native"``: the fused kernels of :mod:`estimators.native` (``torch.ops.kalmanbench``).

A kernel, and the dense differentiable path of :mod:`estimators.dense`, computes the
equations of one class. Each such class is registered (:func:`register`, kept in
:mod:`estimators.registry` and importable from here) with the methods that hold those
equations. An object is served by the nearest registered class in its method resolution
order whose equation methods it has not overridden: a subclass that adds logging or a
property keeps the kernel, a subclass that overrides ``step`` or ``predict_entries`` (the
oracle's known input) takes the reference, and a subclass whose override is equivalent joins
with :func:`register`. Motion models are registered the same way (the kernels know three).

Example:
    >>> from estimators import KalmanFilter, backends
    >>> class LoggingKalmanFilter(KalmanFilter):
    ...     pass
    >>> backends.implementation(LoggingKalmanFilter()) is KalmanFilter
    True
    >>> backends.choose(LoggingKalmanFilter(native=False), [])
    'eager'
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch import Tensor

from estimators import native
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
    return native.available()


def recursion_serves(transition: Tensor) -> bool:
    """Whether the recursion operator (:mod:`estimators.native_recursion`) runs this call (``F``
    ``[N, T, r, 6, 6]``): built, on the CPU, at most :data:`~estimators.native.MAX_MODELS`
    models, and no gradient needed for ``F`` (the adjoint gives none: ``F`` depends on ``dt``
    and fixed turn rates only)."""
    return (transition.device.type == "cpu" and transition.shape[2] <= native.MAX_MODELS
            and not (torch.is_grad_enabled() and transition.requires_grad) and native.available())


def native_serves(estimator, tensors: Sequence[Tensor], components: Sequence = (), parameters: Sequence[Tensor] = (),
                  training: bool = False) -> bool:
    """Whether ``estimator``'s kernel runs this call.

    Args:
        estimator: its ``native`` flag, its class (and ``components``'), by :func:`implementation`,
            and its ``fast_paths_apply()`` where it has one (a filter configured with a
            measurement model or an update the kernel does not compute says no there).
        tensors: the call's inputs and state.
        components: the objects whose equations the kernel also computes (motion models, the
            gain network); each must have a registered implementation.
        parameters: the tensors the step reads beyond ``estimator.parameters()`` (a noise
            std bound as a plain tensor still carries its gradient).
        training: the call wants gradients of the estimator's parameters (only KalmanNet's
            training kernel gives them); otherwise nothing may need a gradient.
    """
    if not estimator.native or implementation(estimator) is None or any(implementation(c) is None for c in components):
        return False
    if not getattr(estimator, "fast_paths_apply", lambda: True)():
        return False
    if training:
        if needs_gradient(tensors):
            return False  # the training kernel differentiates the weights only
    elif needs_gradient(tensors, (*estimator.parameters(), *parameters)):
        return False
    return kernel_accepts(tensors)


def choose(estimator, tensors: Sequence[Tensor], components: Sequence = ()) -> str:
    """Which of :data:`BACKENDS` runs ``estimator``'s step on these inputs (for logs and tests)."""
    if native_serves(estimator, tensors, components):
        return NATIVE
    return COMPILED if getattr(estimator, "compile", False) else EAGER

"""Which class's equations a kernel computes: the registry :mod:`estimators.backends` decides by.

A kernel, and the whole-sequence form of :mod:`estimators.dense`, computes the
equations of one class. Each such class is registered here with the methods that hold those
equations. An object is served by the nearest registered class in its method resolution
order whose equation methods it has not overridden: a subclass that adds logging or a
property keeps the kernel, a subclass that overrides ``step`` or ``predicted_moments`` (the
oracle's known input) takes the torch step, and a subclass whose override is equivalent joins
with :func:`register`. Motion models are registered the same way (the kernels know three).

This module imports nothing of the project's, so that :mod:`estimators.backends` (which
re-exports these names) and every module that registers a class sit above it.
"""

from __future__ import annotations

from collections.abc import Iterable

# class -> (the class whose equations its kernel computes, the methods holding them)
_REGISTRY: dict[type, tuple[type, tuple[str, ...]]] = {}


def register(cls: type, equations: Iterable[str] = ()) -> type:
    """Declare that a kernel (and the whole-sequence form) computes ``cls``'s equations.

    Args:
        cls: an estimator, gain network or motion model class.
        equations: the methods whose arithmetic the kernel replaces; a subclass overriding
            any of them is no longer served by ``cls``'s kernel. Empty for a subclass whose
            overrides are equivalent: it joins its nearest registered base's kernel.
    """
    if equations:
        _REGISTRY[cls] = (cls, tuple(equations))
        return cls
    base = next((b for b in cls.__mro__[1:] if b in _REGISTRY), None)
    if base is None:
        raise ValueError(f"{cls.__name__}: no registered base class to join; give its equation methods")
    _REGISTRY[cls] = _REGISTRY[base]
    return cls


def implementation_class(cls: type) -> type | None:
    """The class whose kernel computes ``cls``'s equations, or None."""
    for base in cls.__mro__:
        if base in _REGISTRY:
            kernel_class, equations = _REGISTRY[base]
            # An overridden equation method: the nearest registered base no longer applies.
            return kernel_class if all(getattr(cls, name) is getattr(base, name) for name in equations) else None
    return None


def implementation(obj) -> type | None:
    """:func:`implementation_class` of ``obj``'s class."""
    return implementation_class(type(obj))

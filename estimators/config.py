"""An estimator's constructor settings, saved beside its state dict and built back from them.

Every estimator, motion model, measurement model and sigma-point set records the arguments it
was constructed with (:class:`Configurable`). :func:`to_config` turns them into the
``class_path``/``init_args`` form a Lightning recipe's YAML uses, nested models included;
:func:`from_config` builds the object back. :func:`save` writes one file holding the config
and the state dict (the learned values, with their dtypes), under a temporary name renamed
when complete; :func:`load` rebuilds the estimator and loads its state. A state dict alone
needs the code that built the estimator; this file does not. The settings are those of the
constructor, defaults included: an attribute changed after construction
(``estimator.native = False``) is not recorded, a learned parameter is (it is in the state
dict), and a model shared by two places comes back as two copies.

Example:
    >>> import torch
    >>> from tempfile import TemporaryDirectory
    >>> from estimators import IMM, ConstantVelocity, ConstantTurn, config
    >>> imm = IMM(models=[ConstantVelocity(noise_std=2.0), ConstantTurn(turn_rate=0.3)],
    ...           transition=[[0.9, 0.1], [0.2, 0.8]])
    >>> config.to_config(imm)["init_args"]["models"][1]
    {'class_path': 'estimators.motion.ConstantTurn', 'init_args': {'turn_rate': 0.3, 'noise_std': 1.0, 'learnable': False, 'learnable_turn_rate': False}}
    >>> with TemporaryDirectory() as folder:
    ...     config.save(imm, f"{folder}/imm.pt")
    ...     restored = config.load(f"{folder}/imm.pt")
    >>> torch.equal(restored.transition_matrix, imm.transition_matrix), restored.models[1].turn_rate
    (True, 0.3)
"""

from __future__ import annotations

import functools
import importlib
import inspect
import os
import secrets
from pathlib import Path
from typing import Any

import torch

FORMAT = "kalmanbench-estimator"
VERSION = 1
_ARGUMENTS = "_init_arguments"


class Configurable:
    """Records the arguments of the most derived ``__init__`` on the instance (a parent's
    ``__init__`` called through ``super()`` does not overwrite them)."""

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if "__init__" in cls.__dict__:
            cls.__init__ = _recording(cls.__init__)

    def init_arguments(self) -> dict[str, Any]:
        """The constructor's arguments by name, its defaults included (a default that changes in
        the code later does not change a saved filter)."""
        return dict(self.__dict__.get(_ARGUMENTS, {}))


def _recording(init):
    signature = inspect.signature(init)

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        init(self, *args, **kwargs)
        if type(self).__init__ is __init__:  # the object's own class, not a parent reached through super()
            bound = signature.bind(self, *args, **kwargs)
            bound.apply_defaults()
            arguments = dict(bound.arguments)
            arguments.pop(next(iter(signature.parameters)))  # self
            for name, parameter in signature.parameters.items():
                if parameter.kind is inspect.Parameter.VAR_KEYWORD:
                    arguments.update(arguments.pop(name, {}))
                elif parameter.kind is inspect.Parameter.VAR_POSITIONAL:
                    arguments[name] = list(arguments.get(name, ()))
            # A snapshot: a list or tensor the caller changes later does not change the record.
            self.__dict__[_ARGUMENTS] = {name: _snapshot(value) for name, value in arguments.items()}

    return __init__


def _snapshot(value):
    if isinstance(value, Configurable):  # a model: its own record describes it
        return value
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, (list, tuple)):
        return [_snapshot(v) for v in value]
    if isinstance(value, dict):
        return {k: _snapshot(v) for k, v in value.items()}
    return value


def _class_path(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def to_config(obj: Configurable) -> dict[str, Any]:
    """``{"class_path": ..., "init_args": {...}}`` of ``obj``; nested models become nested
    configs and tensors lists, so the result is plain Python (YAML or JSON can hold it)."""
    if not isinstance(obj, Configurable):
        raise TypeError(f"to_config: {type(obj).__name__} records no constructor settings "
                        "(expected an estimator, motion model, measurement model or SigmaPoints)")
    where = _class_path(type(obj))
    return {"class_path": where,
            "init_args": {name: _plain(value, f"{where}({name}=...)") for name, value in obj.init_arguments().items()}}


def _plain(value, where: str):
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, Configurable):
        return to_config(value)
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v, where) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v, where) for k, v in value.items()}
    raise TypeError(f"{where}: a {type(value).__name__} cannot be saved as a setting; expected numbers, strings, "
                    "lists, tensors or models")


def from_config(config: dict[str, Any]) -> Configurable:
    """The object :func:`to_config` described, nested models built first. Only classes that
    record their settings (:class:`Configurable`) are built."""
    if not isinstance(config, dict) or "class_path" not in config:
        raise ValueError(f"from_config: expected a dict with 'class_path' (and 'init_args'), got {config!r:.200}")
    where = config["class_path"]
    module_name, _, name = str(where).rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError, ValueError) as err:
        raise ValueError(f"class_path {where!r}: no such class ({type(err).__name__}: {err})") from err
    if not (isinstance(cls, type) and issubclass(cls, Configurable)):
        raise ValueError(f"class_path {where!r} is not an estimator or model (it records no constructor settings)")
    init_args = config.get("init_args") or {}
    if not isinstance(init_args, dict):
        raise ValueError(f"class_path {where!r}: 'init_args' must be a dict of settings, got {type(init_args).__name__}")
    settings = {k: _built(v) for k, v in init_args.items()}
    positional = [name for name, p in inspect.signature(cls.__init__).parameters.items()
                  if p.kind is inspect.Parameter.VAR_POSITIONAL]
    args = settings.pop(positional[0], []) if positional else []
    try:
        return cls(*args, **settings)
    except TypeError as err:
        raise ValueError(f"class_path {where!r}: the settings do not fit its constructor ({err})") from err


def _built(value):
    if isinstance(value, dict):
        return from_config(value) if "class_path" in value else {k: _built(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_built(v) for v in value]
    return value


def save(estimator: torch.nn.Module, path) -> None:
    """One file with the estimator's config and state dict; written to a temporary name in
    the same folder and renamed when complete, so an earlier file of that name survives a
    failure whole."""
    final = Path(path)
    payload = {"format": FORMAT, "version": VERSION, "config": to_config(estimator), "state_dict": estimator.state_dict()}
    temporary = final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        torch.save(payload, temporary)
        os.replace(temporary, final)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def load(path, map_location=None) -> torch.nn.Module:
    """The estimator :func:`save` wrote: built from its config, its state dict loaded with the
    saved dtypes (a float64 estimator comes back float64)."""
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        raise
    except Exception as err:
        raise ValueError(f"{os.fspath(path)!r} is not a readable estimator file ({type(err).__name__}: "
                         f"{str(err).strip().splitlines()[0] if str(err).strip() else 'no message'})") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{os.fspath(path)!r} is not an estimator file: expected {FORMAT!r} with 'config' and "
                         "'state_dict' (written by estimators.config.save)")
    if payload.get("version") != VERSION:
        raise ValueError(f"{os.fspath(path)!r}: format version {payload.get('version')!r}, this code reads {VERSION}")
    estimator = from_config(payload["config"])
    try:
        estimator.load_state_dict(payload["state_dict"], strict=True, assign=True)
    except RuntimeError as err:
        raise ValueError(f"{os.fspath(path)!r}: the state dict does not fit {payload['config']['class_path']} "
                         f"({str(err).splitlines()[0]})") from err
    return estimator

"""Fused CPU kernels of the Kalman filter and IMM step and of KalmanNet's inference, built from C++ on first use.

The torch code in :mod:`estimators.kalman`, :mod:`estimators.imm` and
:mod:`estimators.kalmannet` is the reference: it runs anywhere, is differentiable and can be
compiled. For the commonest case of all, filtering on the CPU with nothing to learn, the
kernels in ``estimators/kernels/`` do the same arithmetic in one pass per block of tracks
(SIMD lanes across tracks, every intermediate in registers or the L1 cache, threads across
blocks), which is several times faster: ``filters.cpp`` one KF or IMM step (bound here),
``kalmannet.cpp`` and ``kalmannet_backward.cpp`` KalmanNet's whole recurrence over a sequence,
its implied covariances and its training backward (bound in :mod:`estimators.native_kalmannet`).
An estimator uses them when every condition holds, and otherwise silently takes the torch path:

* the tensors are on the CPU, float32 or float64, and no gradient is needed (grad mode off,
  or nothing involved requires grad), except KalmanNet's training kernel, which gives the
  gradients of the gain network's weights (and of nothing else);
* the estimator is exactly :class:`~estimators.KalmanFilter` or :class:`~estimators.IMM`
  (subclasses change the equations) over the built-in motion models, at most 8 of them
  (``kMaxModels`` in the source), or exactly :class:`~estimators.KalmanNet` (any motion model:
  it receives ``F(dt)`` as a tensor);
* a C++ compiler is found (``$CXX``, else ``c++`` or ``g++``) and the build succeeds. The
  library is compiled once per source, compiler and CPU into ``$KALMANBENCH_CACHE``
  (default ``~/.cache/kalmanbench``), written under a temporary name and renamed, so a
  concurrent or interrupted build never leaves a broken file.

``KALMANBENCH_NATIVE=0`` switches them off for the process; ``native=False`` on an estimator
switches them off for that estimator. Tests compare the two paths on every output.

Example:
    >>> from estimators import native
    >>> isinstance(native.available(), bool)
    True
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from functools import lru_cache
from pathlib import Path

import torch
from torch import Tensor

from estimators import keys

KERNELS = Path(__file__).with_name("kernels")
SOURCES = (KERNELS / "filters.cpp", KERNELS / "kalmannet.cpp", KERNELS / "kalmannet_backward.cpp")
HEADERS = (KERNELS / "simd.h", KERNELS / "kalmannet.h")
FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-std=c++17", "-shared", "-fPIC", "-pthread"]
ABI_VERSION = 2
KINDS = {"ConstantVelocity": 0, "ConstantAcceleration": 1, "ConstantTurn": 2}


class _Model(ctypes.Structure):
    _fields_ = [("kind", ctypes.c_int64), ("turn_rate", ctypes.c_double), ("noise_variance", ctypes.c_double)]


_POINTERS = ("models", "transition", "initial_probabilities", "z", "R", "dt", "mask", "is_init", "prob_in", "state_in",
             "cov_in", "prior_state", "prior_cov", "post_state", "post_cov", "residual", "innovation_cov",
             "log_likelihood", "updates", "prior_prob", "prob", "model_state", "model_cov")


class _Step(ctypes.Structure):
    # Field order and types mirror struct KbStep in filters.cpp.
    _fields_ = [(name, ctypes.c_int64) for name in ("n", "points", "has_state", "fallback", "n_models", "threads")]
    _fields_ += [("initial_acceleration_variance", ctypes.c_double)]
    _fields_ += [(name, ctypes.c_void_p) for name in _POINTERS]
    _fields_ += [("repaired", ctypes.c_int64)]


def _cpu_identity() -> str:
    """What ``-march=native`` depends on: the CPU model and its feature flags."""
    try:
        info = Path("/proc/cpuinfo").read_text()
        lines = [line for line in info.splitlines() if line.startswith(("model name", "flags", "Features"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _build() -> ctypes.CDLL:
    compiler = _compiler()
    if compiler is None:
        raise RuntimeError("no C++ compiler found ($CXX, c++, g++)")
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True).stdout
    texts = [path.read_text() for path in (*SOURCES, *HEADERS)]
    digest = hashlib.sha256("\n".join([*texts, compiler, version, *FLAGS, _cpu_identity()]).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("KALMANBENCH_CACHE", Path.home() / ".cache" / "kalmanbench"))
    target = cache / f"kernels-{digest}.so"
    if not target.exists():
        cache.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=target.stem, suffix=".so.tmp", dir=cache)
        os.close(fd)
        try:
            result = subprocess.run([compiler, *FLAGS, *map(str, SOURCES), "-o", tmp], capture_output=True, text=True)
            if result.returncode != 0:
                raise RuntimeError(f"{compiler} failed on {', '.join(map(str, SOURCES))}:\n{result.stderr[-2000:]}")
            os.replace(tmp, target)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    library = ctypes.CDLL(str(target))
    library.kb_abi_version.restype = library.kb_max_models.restype = ctypes.c_int64
    if library.kb_abi_version() != ABI_VERSION:
        raise RuntimeError(f"{target}: ABI version {library.kb_abi_version()}, expected {ABI_VERSION}")
    declare(library, ("kb_kalman_step", "kb_imm_step"), _Step)
    return library


def declare(library: ctypes.CDLL, names, arguments: type) -> None:
    """Argument types of the float32 and float64 variants of each kernel in ``names``."""
    for name in names:
        for dtype in ("float32", "float64"):
            getattr(library, f"{name}_{dtype}").argtypes = [ctypes.POINTER(arguments)]
            getattr(library, f"{name}_{dtype}").restype = None


@lru_cache(maxsize=1)
def _library() -> ctypes.CDLL | None:
    if os.environ.get("KALMANBENCH_NATIVE", "1") == "0":
        return None
    try:
        return _build()
    except Exception as err:  # no compiler, a failed build: the torch path stays correct
        warnings.warn(f"kalmanbench native kernels unavailable ({err}); using the torch path")
        return None


def available() -> bool:
    """True when the kernels are built (or build now) and not switched off."""
    return _library() is not None


def model_kind(model) -> int | None:
    """The kernel's code for a motion model, or None: exact built-in classes only, since a
    subclass may change ``F`` or ``Q``."""
    from estimators import motion

    kind = KINDS.get(type(model).__name__)
    return kind if kind is not None and type(model) is getattr(motion, type(model).__name__) else None


def applicable(inputs: list[Tensor], models, parameters: tuple = ()) -> bool:
    """Whether the kernel can run this step (see the module docstring): ``inputs`` are the
    step's inputs and state, ``parameters`` what the step reads beyond the models' noise."""
    parameters = [*parameters, *(m.log_noise_std for m in models)]
    dtype = inputs[0].dtype
    if dtype not in (torch.float32, torch.float64) or inputs[0].numel() == 0 or not available():
        return False
    if len(models) > _library().kb_max_models() or not all(model_kind(m) is not None for m in models):
        return False
    if any(t.device.type != "cpu" or (t.is_floating_point() and t.dtype != dtype) for t in inputs):
        return False
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in (*inputs, *parameters)))


def flat(t: Tensor, batch: int, *shape: int) -> Tensor:
    return t.reshape(batch, *shape).contiguous()


def call(library: ctypes.CDLL, kernel: str, arguments: ctypes.Structure, tensors: dict, dtype) -> None:
    """Point ``arguments``' fields at ``tensors`` (by field name; None stays null) and call the
    ``dtype`` variant of ``kernel``; the tensors must stay alive for the call."""
    for name, tensor in tensors.items():
        if tensor is not None:
            setattr(arguments, name, tensor.data_ptr())
    getattr(library, f"{kernel}_{str(dtype).removeprefix('torch.')}")(ctypes.byref(arguments))


def run_step(
    models,
    z: Tensor,
    R: Tensor,
    mask: Tensor,
    dt: Tensor,
    is_init: Tensor,
    initial_acceleration_variance: float,
    fallback: bool,
    previous: dict,
    transition: Tensor | None = None,
    initial_probabilities: Tensor | None = None,
) -> dict:
    """One KF step (``transition is None``, one model) or IMM step, on the kernel.

    Args:
        models: the motion models (one for the KF).
        z, R, mask, dt, is_init: the step inputs, ``[*B, P, 4]``, ``[*B, P, 4, 4]``, ``[*B, P]``,
            ``[*B]``, ``[*B]``.
        fallback: repair unfactorable float32 tracks in float64 (float64 needs no repair).
        previous: the previous step's state keys (empty where every track starts here).
        transition, initial_probabilities: the IMM's Markov matrix and start probabilities.

    Returns:
        The step's outputs keyed as the torch path's ``step``.
    """
    library = _library()
    batch_shape, points = z.shape[:-2], z.shape[-2]
    n, dtype, r = batch_shape.numel(), z.dtype, len(models)
    imm = transition is not None
    inputs = {
        "z": flat(z, n, points, 4), "R": flat(R, n, points, 4, 4), "mask": flat(mask, n, points),
        "dt": flat(dt, n), "is_init": flat(is_init, n),
    }
    state_key = keys.IMM_PROBABILITIES if imm else keys.POSTERIOR_STATE
    has_state = state_key in previous
    if has_state and imm:
        inputs.update(prob_in=flat(previous[keys.IMM_PROBABILITIES], n, r), state_in=flat(previous[keys.IMM_STATE], n, r, 6),
                      cov_in=flat(previous[keys.IMM_COVARIANCE], n, r, 36))
    elif has_state:
        inputs.update(state_in=flat(previous[keys.POSTERIOR_STATE], n, 6), cov_in=flat(previous[keys.POSTERIOR_COVARIANCE], n, 36))
    empty = lambda *shape, dtype=dtype: torch.empty(n, *shape, dtype=dtype)
    out = {
        "prior_state": empty(6), "prior_cov": empty(6, 6), "post_state": empty(6), "post_cov": empty(6, 6),
        "residual": empty(points, 4), "innovation_cov": empty(points, 4, 4), "log_likelihood": empty(points),
        "updates": empty(points, dtype=torch.bool),
    }
    if imm:
        out.update(prior_prob=empty(r), prob=empty(r), model_state=empty(r, 6), model_cov=empty(r, 6, 6))
    model_array = (_Model * r)(*[
        _Model(model_kind(m), float(getattr(m, "turn_rate", 0.0)), float(m.noise_std.detach()) ** 2) for m in models])
    tables = {}
    if imm:
        tables["transition"] = transition.detach().to("cpu", torch.float64).contiguous()
        tables["initial_probabilities"] = initial_probabilities.detach().to("cpu", torch.float64).contiguous()
    arguments = _Step(n=n, points=points, has_state=int(has_state), fallback=int(fallback), n_models=r,
                      threads=torch.get_num_threads(), initial_acceleration_variance=initial_acceleration_variance,
                      models=ctypes.cast(model_array, ctypes.c_void_p))
    call(library, f"kb_{'imm' if imm else 'kalman'}_step", arguments, {**inputs, **out, **tables}, dtype)

    shaped = lambda t, *shape: t.reshape(*batch_shape, *shape)
    result = {
        keys.PRIOR_STATE: shaped(out["prior_state"], 6),
        keys.PRIOR_COVARIANCE: shaped(out["prior_cov"], 6, 6),
        keys.POSTERIOR_STATE: shaped(out["post_state"], 6),
        keys.POSTERIOR_COVARIANCE: shaped(out["post_cov"], 6, 6),
        keys.POSTERIOR_COVARIANCE_KNOWN: torch.ones(*batch_shape, 6, 6, dtype=torch.bool),
        keys.INNOVATION_RESIDUAL: shaped(out["residual"], points, 4),
        keys.INNOVATION_COVARIANCE: shaped(out["innovation_cov"], points, 4, 4),
        keys.INNOVATION_LOG_LIKELIHOOD: shaped(out["log_likelihood"], points),
        keys.INNOVATION_MASK: shaped(out["updates"], points),
    }
    if imm:
        result.update({
            keys.IMM_PRIOR_PROBABILITIES: shaped(out["prior_prob"], r),
            keys.IMM_PROBABILITIES: shaped(out["prob"], r),
            keys.IMM_STATE: shaped(out["model_state"], r, 6),
            keys.IMM_COVARIANCE: shaped(out["model_cov"], r, 6, 6),
        })
    return result

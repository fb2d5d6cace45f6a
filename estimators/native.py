"""Fused CPU kernels of the Kalman filter and IMM step and of KalmanNet's inference, built from C++ on first use.

The torch code in :mod:`estimators.kalman`, :mod:`estimators.imm` and
:mod:`estimators.kalmannet` is the reference: it runs anywhere, is differentiable and can be
compiled. For the commonest case of all, filtering on the CPU with nothing to learn, the
kernels in ``estimators/kernels/`` do the same arithmetic in one pass per block of tracks
(SIMD lanes across tracks, every intermediate in registers or the L1 cache, threads across
blocks), which is several times faster: ``filters.cpp`` one KF or IMM step, ``kalmannet.cpp``
KalmanNet's whole recurrence over a sequence with the covariances its gains imply. An
estimator uses them when every condition holds, and otherwise silently takes the torch path:

* the tensors are on the CPU, float32 or float64, and no gradient is needed (grad mode off,
  or nothing involved requires grad);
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
SOURCES = (KERNELS / "filters.cpp", KERNELS / "kalmannet.cpp")
HEADERS = (KERNELS / "simd.h",)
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


# KalmanNet's weights in the order of enum KbWeight in kalmannet.cpp: (module path, attribute).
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
# KalmanNet's recurrent state in the order of enum KbState, with each entry's size.
KALMANNET_STATE = {
    keys.POSTERIOR_STATE: 6, keys.KALMANNET_HIDDEN_Q: 36, keys.KALMANNET_HIDDEN_SIGMA: 36, keys.KALMANNET_HIDDEN_S: 16,
    keys.KALMANNET_LAST_POSTERIOR: 6, keys.KALMANNET_PREVIOUS_POSTERIOR: 6, keys.KALMANNET_LAST_PRIOR: 6,
    keys.KALMANNET_LAST_MEASUREMENT: 4,
}


class _KalmanNet(ctypes.Structure):
    # Field order and types mirror struct KbKalmanNet in kalmannet.cpp.
    _fields_ = [(name, ctypes.c_int64) for name in ("n", "steps", "points", "has_state", "threads", "in_mult", "fc2_hidden",
                                                    "covariances")]
    _fields_ += [("weights", ctypes.c_void_p * len(_KALMANNET_WEIGHTS))]
    _fields_ += [(name, ctypes.c_void_p) for name in ("initial_q", "initial_sigma", "initial_s", "state_scale", "z",
                                                      "transition", "init_state", "R", "init_cov", "updates", "is_init")]
    _fields_ += [("state_in", ctypes.c_void_p * len(KALMANNET_STATE)), ("state_out", ctypes.c_void_p * len(KALMANNET_STATE))]
    _fields_ += [(name, ctypes.c_void_p) for name in ("prior_state", "gain", "residual", "prior_cov", "post_cov", "innovation_cov",
                                                      "log_likelihood", "covariance_valid", "innovation_valid", "tape")]
    _fields_ += [("n_pad", ctypes.c_int64), ("tape_offsets", ctypes.c_void_p), ("grad_state", ctypes.c_void_p * len(KALMANNET_STATE))]
    _fields_ += [(name, ctypes.c_void_p) for name in ("grad_prior", "grad_gain", "grad_residual")]
    _fields_ += [("grad_fc2", ctypes.c_void_p * 4)]


def _tape_layout(in_mult: int) -> dict:
    """The training tape's fields (enum KbTape in kalmannet.cpp, same order) and their rows."""
    wide, s_width = 6 * in_mult, 16 + 8 * in_mult
    rows = {
        "f4": 6, "f3": 6, "f12": 8, "norms": 3, "a5": wide, "h_q": 36, "gates_q": 144, "sigma_in": 36 + wide, "h_sigma": 36,
        "gates_sigma": 144, "s_in": s_width, "h_s": 16, "gates_s": 64, "fc2_in": 52, "fc3_in": 40,
        "fc4_in": 72, "h_sigma_new": 36,
        "d5": wide, "dgi_q": 108, "dgh_q": 108, "d6": wide, "dgi_sigma": 108, "dgh_sigma": 108, "d1": 16, "d7": 8 * in_mult,
        "dgi_s": 48, "dgh_s": 48, "d2b": 24, "d3": 36, "d4": 36,
    }
    layout, offset = {}, 0
    for name, count in rows.items():
        layout[name] = (offset, count)
        offset += count
    return layout


# Where each weight's gradient comes from: (delta field, input field, input rows) for a
# weight, (delta field,) for a bias, (index into the kernel's grad_fc2,) for FC2's; in the
# order of _KALMANNET_WEIGHTS.
_GRADIENTS = (
    ("d5", "f4"), ("d5",), ("dgi_q", "a5"), ("dgh_q", "h_q"), ("dgi_q",), ("dgh_q",), ("d6", "f3"), ("d6",),
    ("dgi_sigma", "sigma_in"), ("dgh_sigma", "h_sigma"), ("dgi_sigma",), ("dgh_sigma",), ("d1", "fc2_in", 36), ("d1",),
    ("d7", "f12"), ("d7",), ("dgi_s", "s_in"), ("dgh_s", "h_s"), ("dgi_s",), ("dgh_s",), (0,), (1,), (2,), (3,),
    ("d3", "fc3_in"), ("d3",), ("d4", "fc4_in"), ("d4",),
)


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
    library.kb_abi_version.restype = library.kb_max_models.restype = library.kb_kalmannet_weights.restype = ctypes.c_int64
    if library.kb_abi_version() != ABI_VERSION:
        raise RuntimeError(f"{target}: ABI version {library.kb_abi_version()}, expected {ABI_VERSION}")
    library.kb_kalmannet_tape_fields.restype = ctypes.c_int64
    if library.kb_kalmannet_weights() != len(_KALMANNET_WEIGHTS) or library.kb_kalmannet_tape_fields() != len(_tape_layout(5)):
        raise RuntimeError(f"{target}: KalmanNet weights or tape fields differ from native.py's")
    for name, arguments in (("kb_kalman_step", _Step), ("kb_imm_step", _Step), ("kb_kalmannet", _KalmanNet),
                            ("kb_kalmannet_backward", _KalmanNet)):
        for dtype in ("float32", "float64"):
            getattr(library, f"{name}_{dtype}").argtypes = [ctypes.POINTER(arguments)]
            getattr(library, f"{name}_{dtype}").restype = None
    return library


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


def _flat(t: Tensor, batch: int, *shape: int) -> Tensor:
    return t.reshape(batch, *shape).contiguous()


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
        "z": _flat(z, n, points, 4), "R": _flat(R, n, points, 4, 4), "mask": _flat(mask, n, points),
        "dt": _flat(dt, n), "is_init": _flat(is_init, n),
    }
    state_key = keys.IMM_PROBABILITIES if imm else keys.POSTERIOR_STATE
    has_state = state_key in previous
    if has_state and imm:
        inputs.update(prob_in=_flat(previous[keys.IMM_PROBABILITIES], n, r), state_in=_flat(previous[keys.IMM_STATE], n, r, 6),
                      cov_in=_flat(previous[keys.IMM_COVARIANCE], n, r, 36))
    elif has_state:
        inputs.update(state_in=_flat(previous[keys.POSTERIOR_STATE], n, 6), cov_in=_flat(previous[keys.POSTERIOR_COVARIANCE], n, 36))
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
    for name, tensor in (*inputs.items(), *out.items(), *tables.items()):
        setattr(arguments, name, tensor.data_ptr())
    kernel = f"kb_{'imm' if imm else 'kalman'}_step_{str(dtype).removeprefix('torch.')}"
    getattr(library, kernel)(ctypes.byref(arguments))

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


def _kalmannet_weights(network) -> list[Tensor]:
    """The network's parameters in kernel order (FC2's output weight transposed), detached."""
    parameters = dict(network.named_parameters())
    weights = []
    for block, name in _KALMANNET_WEIGHTS:
        weight = parameters[f"{block}.{name}"].detach()
        weights.append((weight.t() if (block, name) == ("fc2.2", "weight") else weight).contiguous())
    return weights


def _kalmannet_call(kernel: str, network, tensors: dict, state_in: list, state_out: list, grad_state: list = (),
                    grad_fc2: list = (), **sizes) -> None:
    """Fill struct KbKalmanNet from ``tensors`` (by field name; None stays null) and call
    ``kernel``; the tensors must stay alive for the call (the caller holds them)."""
    arguments = _KalmanNet(threads=torch.get_num_threads(), in_mult=network.fc5[0].out_features // 6,
                           fc2_hidden=network.fc2[0].out_features, **sizes)
    for name, tensor in tensors.items():
        if tensor is not None and name != "weights":
            setattr(arguments, name, tensor.data_ptr())
    for i, weight in enumerate(tensors["weights"]):
        arguments.weights[i] = weight.data_ptr()
    for array, values in ((arguments.state_in, state_in), (arguments.state_out, state_out), (arguments.grad_state, grad_state),
                          (arguments.grad_fc2, grad_fc2)):
        for i, tensor in enumerate(values):
            array[i] = None if tensor is None else tensor.data_ptr()
    getattr(_library(), f"{kernel}_{str(tensors['z'].dtype).removeprefix('torch.')}")(ctypes.byref(arguments))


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
        network: the :class:`~estimators.kalmannet.GainNetwork`, weights in ``z``'s dtype.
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
    n, steps, points = z.shape[:3]
    dtype, covariances = z.dtype, R is not None
    tensors = {"z": z, "updates": updates, "transition": transition, "is_init": is_init, "init_state": init_state,
               "R": R, "init_cov": init_cov, "state_scale": state_scale}
    tensors = {name: None if t is None else t.to(dtype if t.is_floating_point() else t.dtype).contiguous() for name, t in tensors.items()}
    tensors.update(zip(("initial_q", "initial_sigma", "initial_s"), (t.to(dtype).contiguous() for t in initial_hidden)))
    tensors["weights"] = _kalmannet_weights(network)
    state_in = [_flat(state[k], n, d) for k, d in KALMANNET_STATE.items()] if state else []
    state_out = {k: torch.empty(n, steps, d, dtype=dtype) for k, d in KALMANNET_STATE.items()}
    empty = lambda *shape, dtype=dtype: torch.empty(n, steps, *shape, dtype=dtype)
    out = {"prior_state": empty(6), "gain": empty(points, 6, 4), "residual": empty(points, 4)}
    if covariances:
        out.update(prior_cov=empty(6, 6), post_cov=empty(6, 6), innovation_cov=empty(points, 4, 4),
                   log_likelihood=empty(points), covariance_valid=empty(dtype=torch.bool),
                   innovation_valid=empty(points, dtype=torch.bool))
    tensors.update(out)
    sizes = dict(n=n, steps=steps, points=points, has_state=int(bool(state)), covariances=int(covariances))
    if tape is not None:
        tensors["tape"] = tape
        tensors["tape_offsets"] = _tape_offsets(network)
        sizes["n_pad"] = tape.shape[1] // (steps * points)
    _kalmannet_call("kb_kalmannet", network, tensors, state_in, list(state_out.values()), **sizes)
    result = {keys.PRIOR_STATE: out["prior_state"], **state_out, "gains": out["gain"], "residuals": out["residual"]}
    if covariances:
        result.update({
            keys.PRIOR_COVARIANCE: out["prior_cov"], keys.POSTERIOR_COVARIANCE: out["post_cov"],
            keys.INNOVATION_COVARIANCE: out["innovation_cov"], keys.INNOVATION_LOG_LIKELIHOOD: out["log_likelihood"],
            keys.KALMANNET_COVARIANCE_VALID: out["covariance_valid"], keys.KALMANNET_INNOVATION_VALID: out["innovation_valid"],
        })
    return result


def _tape_offsets(network) -> Tensor:
    layout = _tape_layout(network.fc5[0].out_features // 6)
    offsets = [offset for offset, _ in layout.values()]
    return torch.tensor([*offsets, offsets[-1] + list(layout.values())[-1][1]], dtype=torch.int64)


def _huge_page_tensor(numel: int, dtype) -> Tensor:
    """``torch.empty`` whose memory the kernel is asked to back with 2 MB pages (Linux
    ``madvise``; elsewhere a no-op). The tape's rows lie a whole sequence apart, so with 4 kB
    pages nearly every store of a block's row misses the TLB."""
    tensor = torch.empty(numel, dtype=dtype)
    huge = 2 << 20
    start = -(-tensor.data_ptr() // huge) * huge
    end = (tensor.data_ptr() + numel * tensor.element_size()) // huge * huge
    if end > start:
        try:
            ctypes.CDLL(None, use_errno=True).madvise(ctypes.c_void_p(start), ctypes.c_size_t(end - start), 14)  # MADV_HUGEPAGE
        except (OSError, AttributeError):
            pass
    return tensor


class _TapeBuffer:
    """The training tape's memory, reused across batches: first-touching ~0.5 GB (batch 256,
    T = 100) costs ~0.1 s of page faults, as much as the rest of the backward. At most one
    idle buffer is kept (the largest); :func:`release_training_memory` drops it."""

    idle: list = []

    def __init__(self, rows: int, columns: int, dtype) -> None:
        need = rows * columns
        spare = [b for b in _TapeBuffer.idle if b.dtype == dtype and b.numel() >= need]
        self.buffer = spare[0] if spare else _huge_page_tensor(need, dtype)
        if spare:
            _TapeBuffer.idle.remove(spare[0])
        self.matrix = self.buffer[:need].view(rows, columns)

    def __del__(self) -> None:
        if not _TapeBuffer.idle or _TapeBuffer.idle[0].numel() < self.buffer.numel():
            _TapeBuffer.idle[:] = [self.buffer]


def release_training_memory() -> None:
    """Drop the idle training tape (see :func:`train_kalmannet`)."""
    _TapeBuffer.idle.clear()


class _KalmanNetSequence(torch.autograd.Function):
    """The kernel's recurrence as an autograd function of the network's weights."""

    @staticmethod
    def forward(ctx, network, inputs: dict, *parameters):
        n, steps, points = inputs["z"].shape[:3]
        lanes = 64 // inputs["z"].element_size()  # one AVX-512 register; a multiple of the AVX2 one
        n_pad = -(-n // lanes) * lanes
        layout = _tape_layout(network.fc5[0].out_features // 6)
        rows = sum(count for _, count in layout.values())
        tape = _TapeBuffer(rows, steps * points * n_pad, inputs["z"].dtype)
        out = run_kalmannet(network, **inputs, tape=tape.matrix)
        ctx.network, ctx.inputs, ctx.tape, ctx.layout, ctx.out = network, inputs, tape, layout, out
        ctx.mark_non_differentiable(out[keys.KALMANNET_LAST_MEASUREMENT])
        return tuple(out[k] for k in _SEQUENCE_OUTPUTS)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grads):
        if ctx.tape is None:
            raise RuntimeError("KalmanNet's training kernel supports one backward per forward (its tape is then released); "
                               "for retain_graph=True use KalmanNet(native=False)")
        network, inputs, tape, layout, out = ctx.network, ctx.inputs, ctx.tape, ctx.layout, ctx.out
        grad = dict(zip(_SEQUENCE_OUTPUTS, grads))
        z = inputs["z"]
        n, steps, points = z.shape[:3]
        dtype = z.dtype
        as_input = lambda t: None if t is None else t.to(dtype).contiguous()
        tensors = {"z": z, "updates": inputs["updates"].contiguous(), "transition": inputs["transition"].to(dtype).contiguous(),
                   "is_init": inputs["is_init"].contiguous(), "state_scale": as_input(inputs["state_scale"]),
                   "gain": out["gains"], "residual": out["residuals"], "tape": tape.matrix, "tape_offsets": _tape_offsets(network),
                   "grad_prior": as_input(grad[keys.PRIOR_STATE]), "grad_gain": as_input(grad["gains"]),
                   "grad_residual": as_input(grad["residuals"]), "weights": _kalmannet_weights(network)}
        # z is the measurement itself: no gradient reaches it, nor anything through it.
        grad_state = [as_input(grad[k]) if k != keys.KALMANNET_LAST_MEASUREMENT else None for k in KALMANNET_STATE]
        fc2_hidden, fc2_out = network.fc2[0], network.fc2[2]
        grad_fc2 = [torch.empty_like(t, dtype=dtype) for t in (fc2_hidden.weight, fc2_hidden.bias, fc2_out.weight, fc2_out.bias)]
        _kalmannet_call("kb_kalmannet_backward", network, tensors, [], [], grad_state, grad_fc2, n=n, steps=steps, points=points,
                        has_state=int(bool(inputs["state"])), n_pad=tape.matrix.shape[1] // (steps * points))
        field = lambda name, rows=None: tape.matrix[layout[name][0]:layout[name][0] + (rows or layout[name][1])]
        ones = torch.ones(tape.matrix.shape[1], dtype=dtype)
        weight_grads = []
        for (block, name), source, needed in zip(_KALMANNET_WEIGHTS, _GRADIENTS, ctx.needs_input_grad[2:]):
            if not needed:
                weight_grads.append(None)
            elif isinstance(source[0], int):
                weight_grads.append(grad_fc2[source[0]])
            elif len(source) == 1:
                weight_grads.append(field(source[0]) @ ones)
            else:  # delta Xᵀ, the factor with fewer rows first (MKL is faster that way round, measured)
                delta, inputs_ = field(source[0]), field(*source[1:])
                weight_grads.append(delta @ inputs_.t() if len(delta) <= len(inputs_) else (inputs_ @ delta.t()).t())
        ctx.tape = None  # the tape goes back to the pool
        return (None, None, *weight_grads)


# What _KalmanNetSequence returns, in order.
_SEQUENCE_OUTPUTS = (keys.PRIOR_STATE, *KALMANNET_STATE, "gains", "residuals")


def train_kalmannet(network, initial_hidden, state_scale, z, updates, transition, is_init, init_state, state: dict) -> dict:
    """:func:`run_kalmannet` (without covariances) differentiable in the network's weights.

    The forward records each layer's inputs and activations on a tape; the backward runs the
    adjoint recurrence on the kernel (writing every layer's deltas to the tape) and then takes
    each weight's gradient as one product ``delta Xᵀ`` over all steps, points and tracks. No
    gradient flows to the inputs (the caller checks that none needs one).
    """
    inputs = dict(initial_hidden=initial_hidden, state_scale=state_scale, z=z, updates=updates, transition=transition,
                  is_init=is_init, init_state=init_state, state=state)
    parameters = dict(network.named_parameters())
    outputs = _KalmanNetSequence.apply(network, inputs, *(parameters[f"{b}.{n}"] for b, n in _KALMANNET_WEIGHTS))
    return dict(zip(_SEQUENCE_OUTPUTS, outputs))

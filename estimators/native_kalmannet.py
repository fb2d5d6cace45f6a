"""KalmanNet's CPU kernels (``estimators/kernels/kalmannet*.cpp``): inference and training.

Built and loaded with the filters' kernels by :mod:`estimators.native` (same conditions, same
switches). :func:`run_kalmannet` runs KalmanNet's whole recurrence over ``[N, T]`` sequences,
optionally with the covariances its gains imply; :func:`train_kalmannet` is the same forward
as an autograd function of the gain network's weights, whose backward is the adjoint
recurrence on the kernel. :class:`~estimators.KalmanNet` chooses between them and its torch
path; the tests compare every output and every gradient with the torch path.

Example:
    >>> from estimators import native_kalmannet
    >>> len(native_kalmannet.KALMANNET_STATE)
    8
"""

from __future__ import annotations

import ctypes
from functools import lru_cache

import torch
from torch import Tensor

from estimators import keys, native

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



@lru_cache(maxsize=1)
def _kernels() -> ctypes.CDLL:
    """The built library with the KalmanNet kernels declared and their layout checked."""
    library = native._library()
    library.kb_kalmannet_weights.restype = library.kb_kalmannet_tape_fields.restype = ctypes.c_int64
    if library.kb_kalmannet_weights() != len(_KALMANNET_WEIGHTS) or library.kb_kalmannet_tape_fields() != len(_tape_layout(5)):
        raise RuntimeError("the KalmanNet kernels' weights or tape fields differ from estimators/native_kalmannet.py's")
    native.declare(library, ("kb_kalmannet", "kb_kalmannet_backward"), _KalmanNet)
    return library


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
    """Fill struct KbKalmanNet from ``tensors`` (by field name; the weights and the state and
    gradient lists by position) and call ``kernel``; the tensors must stay alive for the call."""
    arguments = _KalmanNet(threads=torch.get_num_threads(), in_mult=network.fc5[0].out_features // 6,
                           fc2_hidden=network.fc2[0].out_features, **sizes)
    for array, values in ((arguments.weights, tensors["weights"]), (arguments.state_in, state_in),
                          (arguments.state_out, state_out), (arguments.grad_state, grad_state), (arguments.grad_fc2, grad_fc2)):
        for i, tensor in enumerate(values):
            array[i] = None if tensor is None else tensor.data_ptr()
    fields = {name: tensor for name, tensor in tensors.items() if name != "weights"}
    native.call(_kernels(), kernel, arguments, fields, tensors["z"].dtype)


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
    state_in = [native.flat(state[k], n, d) for k, d in KALMANNET_STATE.items()] if state else []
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
    ``madvise``; elsewhere a no-op). The tape's rows lie a whole sequence apart: with 2 MB
    pages fewer of a block's stores miss the TLB, and a first touch faults 512x fewer pages."""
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
    """The training tape's memory (~160 MB in float32 for batch 256, T = 100, one point per
    step), reused across batches: first-touching fresh memory costs ~0.2 ms per MB in page
    faults (measured), a third of the backward. At most one idle buffer is kept (the
    largest); :func:`release_training_memory` drops it."""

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
        ctx.save_for_backward(*parameters)  # for autograd's check that no weight changed in place before backward
        ctx.mark_non_differentiable(out[keys.KALMANNET_LAST_MEASUREMENT])
        return tuple(out[k] for k in _SEQUENCE_OUTPUTS)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grads):
        if ctx.tape is None:
            raise RuntimeError("KalmanNet's training kernel supports one backward per forward (its tape is then released); "
                               "for retain_graph=True use KalmanNet(native=False)")
        ctx.saved_tensors  # raises if a weight was modified in place since the forward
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
    adjoint recurrence on the kernel, writing every layer's deltas to the tape (FC2's weight
    gradients it accumulates itself, recomputing FC2's hidden layer), and then takes each
    other weight's gradient as one product ``delta Xᵀ`` over all steps, points and tracks. No
    gradient flows to the inputs (the caller checks that none needs one).
    """
    inputs = dict(initial_hidden=initial_hidden, state_scale=state_scale, z=z, updates=updates, transition=transition,
                  is_init=is_init, init_state=init_state, state=state)
    parameters = dict(network.named_parameters())
    outputs = _KalmanNetSequence.apply(network, inputs, *(parameters[f"{b}.{n}"] for b, n in _KALMANNET_WEIGHTS))
    return dict(zip(_SEQUENCE_OUTPUTS, outputs))

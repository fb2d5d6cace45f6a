"""Fused CPU kernels of the Kalman filter and IMM step and of KalmanNet's inference and
training, as PyTorch operators (``torch.ops.kalmanbench``), built from C++ on first use.

The torch code in :mod:`estimators.kalman`, :mod:`estimators.imm` and
:mod:`estimators.kalmannet` is the reference: it runs anywhere, is differentiable and can be
compiled. For the commonest case of all, filtering on the CPU with nothing to learn, the
kernels in ``estimators/kernels/`` do the same arithmetic in one pass per block of tracks
(SIMD lanes across tracks, every intermediate in registers or the L1 cache, torch's intra-op
threads across blocks), which is several times faster. ``ops.cpp`` registers them with
``TORCH_LIBRARY``, checking every tensor (device, dtype, shape, contiguity) before a kernel
reads it:

* ``kalmanbench::filter_step``: one KF or IMM step (:func:`run_step`);
* ``kalmanbench::filter_sequence``: the same over whole ``[N, T]`` sequences in one call, tiles
  of 256 tracks through all their steps (a tile's inputs copied time-major into a buffer that
  stays in cache), each step's kept outputs streamed from a scratch in cache into ``[T, N, ...]``
  tensors (:func:`run_sequence`, what ``rollout`` runs when no gradient is needed);
* ``kalmanbench::imm_recursion``, ``imm_recursion_backward``: the IMM's whole-sequence
  recursion (a Kalman filter's as one mode) and its adjoint: the fast differentiable path of
  both filters on the CPU (:mod:`estimators.native_recursion`, which registers its autograd
  formula);
* ``kalmanbench::kalmannet``, ``kalmannet_train``, ``kalmannet_backward``: KalmanNet's whole
  recurrence over a sequence, its implied covariances, and its training forward and backward
  (:mod:`estimators.native_kalmannet`, which registers the training operator's autograd
  formula).

Large outputs (a step's or a sequence's, KalmanNet's training tape) take their memory from a
pool that keeps what the caller frees for the next call (:func:`release_memory` frees it):
fresh memory's page faults cost more than the kernels writing it.

Every operator has a fake implementation (registered here), so ``torch.compile``,
``torch.export`` and ``torch.library.opcheck`` trace through them. Which estimator runs on
them, and when, is decided in one place, :mod:`estimators.backends`.

The library is built with :func:`torch.utils.cpp_extension.load` (ninja, torch's headers, the
CPU's own instruction set: ``-march=native`` on x86-64, ``-mcpu=native`` on aarch64) once per
source, compiler flags, torch version and CPU into ``$KALMANBENCH_CACHE`` (default
``~/.cache/kalmanbench``), under a file lock that the operating system releases if the
building process dies, so concurrent first builds (DDP ranks, test workers) build once and a
killed build leaves nothing behind that blocks the next. A one-line notice says when it
builds. Without a compiler, or if the build fails, everything takes the torch path with one
warning. ``KALMANBENCH_NATIVE=0`` switches the kernels off for the process; ``native=False``
on an estimator switches them off for that estimator. ``KALMANBENCH_MARCH`` builds for a
named instruction set instead of the CPU's own (another library in the cache);
``KALMANBENCH_POISON=1`` fills the kernels' uninitialised memory with NaN (:func:`poison_memory`).

Example:
    >>> from estimators import native
    >>> isinstance(native.available(), bool)
    True
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import shutil
import sys
import warnings
from functools import lru_cache
from pathlib import Path

import torch
from torch import Tensor

from estimators import keys, native_kalmannet, native_recursion

KERNELS = Path(__file__).with_name("kernels")
SOURCES = tuple(KERNELS / name for name in ("ops.cpp", "filters.cpp", "recursion.cpp", "kalmannet.cpp", "kalmannet_backward.cpp"))
HEADERS = tuple(KERNELS / name for name in ("kernels.h", "simd.h", "kalmannet.h"))
FLAGS = ["-O3", "-fno-math-errno", "-fno-trapping-math"]
MAX_MODELS = 8  # kMaxModels in kernels.h: the IMM modes the step kernel holds in registers


def thread_flags() -> list[str]:
    """ATen's ``parallel_for`` is inline OpenMP in torch builds that use OpenMP (Linux wheels):
    without ``-fopenmp`` its pragma is ignored and the kernels run on one thread."""
    return ["-fopenmp"] if torch.backends.openmp.is_available() and platform.system() == "Linux" else []


def machine_flags(machine: str | None = None) -> list[str]:
    """Tuning for the building machine's own CPU (the library is built where it runs), or for
    the instruction set ``$KALMANBENCH_MARCH`` names (``-march=`` on x86-64, e.g. ``x86-64-v3``
    for AVX2 on a CPU that has AVX-512: the tests run at a narrower SIMD level that way)."""
    machine = (machine or platform.machine()).lower()
    chosen = os.environ.get("KALMANBENCH_MARCH", "").strip()
    if chosen:
        return [f"-mcpu={chosen}" if machine in ("aarch64", "arm64") else f"-march={chosen}"]
    if machine in ("x86_64", "amd64"):
        return ["-march=native"]
    if machine in ("aarch64", "arm64"):
        return ["-mcpu=native"]
    return []


def _cpu_identity() -> str:
    """What the native tuning depends on: the CPU model and its feature flags."""
    try:
        info = Path("/proc/cpuinfo").read_text()
        lines = [line for line in info.splitlines() if line.startswith(("model name", "flags", "Features", "CPU part"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


@contextlib.contextmanager
def _exclusive(path: Path):
    """An exclusive lock on ``path`` for the block; the OS drops it if the process dies."""
    try:
        import fcntl
    except ImportError:  # not POSIX: cpp_extension's own lock file still serialises builds
        yield
        return
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _ninja_on_path() -> None:
    """cpp_extension runs ``ninja`` from PATH; the ``ninja`` wheel's lies beside the interpreter."""
    if shutil.which("ninja") is None:
        try:
            import ninja

            os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
        except ImportError:
            pass


def build_target() -> tuple[str, Path, list[str]]:
    """The library's name (a digest of what the build depends on), its build directory in
    the cache, and the compiler flags."""
    flags = [*FLAGS, *machine_flags(), *thread_flags()]
    texts = [path.read_text() for path in (*SOURCES, *HEADERS)]
    digest = hashlib.sha256("\n".join([*texts, *flags, torch.__version__, os.environ.get("CXX", ""), _cpu_identity()]).encode())
    name = f"kalmanbench_kernels_{digest.hexdigest()[:16]}"
    cache = Path(os.environ.get("KALMANBENCH_CACHE", Path.home() / ".cache" / "kalmanbench"))
    return name, cache / name, flags


def _build() -> None:
    """Build (once) and load the operator library."""
    from torch.utils import cpp_extension

    name, build_directory, flags = build_target()
    cache = build_directory.parent
    library, built = build_directory / f"{name}.so", build_directory / "built"
    build_directory.mkdir(parents=True, exist_ok=True)
    with _exclusive(cache / f"{name}.lock"):
        if not built.exists():
            # Whoever holds the lock is the only builder: a baton file here is a killed build's.
            (build_directory / "lock").unlink(missing_ok=True)
            _ninja_on_path()
            print(f"kalmanbench: building the native kernels into {build_directory} (once, about a minute)", file=sys.stderr)
            try:
                cpp_extension.load(name, [str(s) for s in SOURCES], extra_cflags=flags, extra_ldflags=thread_flags(),
                                   build_directory=str(build_directory), is_python_module=False, verbose=False)
            except Exception as err:  # the compiler's output is the useful part: keep its end
                raise RuntimeError(str(err)[-3000:]) from None
            built.write_text(str(library))
        else:
            torch.ops.load_library(str(library))
    _register_fakes()


def compiler() -> str | None:
    """The C++ compiler cpp_extension will use (``$CXX``, else ``c++``), or None."""
    return shutil.which(os.environ.get("CXX", "c++"))


@lru_cache(maxsize=1)
def _loaded() -> bool:
    if os.environ.get("KALMANBENCH_NATIVE", "1") == "0":
        return False
    try:
        _build()
        return True
    except Exception as err:  # no compiler, a failed build: the torch path stays correct
        warnings.warn(f"kalmanbench native kernels unavailable ({err}); using the torch path")
        return False


def available() -> bool:
    """True when the kernels are built (or build now) and not switched off."""
    return _loaded()


@lru_cache(maxsize=1)  # once per process, however often the library is (re)loaded
def _register_fakes() -> None:
    """Output shapes of every operator, for torch.compile, torch.export and opcheck."""

    def filter_outputs(z, kinds, transition, time: tuple) -> list[Tensor]:
        n, points, r = z.shape[0], z.shape[len(time) + 1], len(kinds)
        new = lambda *shape, dtype=z.dtype: z.new_empty((*time, *shape), dtype=dtype)
        out = [new(n, 6), new(n, 6, 6), new(n, 6), new(n, 6, 6), new(n, points, 4), new(n, points, 4, 4), new(n, points),
               new(n, points, dtype=torch.bool)]
        if transition is not None:
            out += [new(n, r), new(n, r), new(n, r, 6), new(n, r, 6, 6)]
        return out

    @torch.library.register_fake("kalmanbench::filter_step")
    def _(z, R, mask, dt, is_init, probabilities, state, covariance, kinds, turn_rates, noise_variances, transition,
          initial_probabilities, initial_acceleration_variance, fallback):
        return filter_outputs(z, kinds, transition, ())

    @torch.library.register_fake("kalmanbench::filter_sequence")
    def _(z, R, mask, dt, is_init, probabilities, state, covariance, kinds, turn_rates, noise_variances, transition,
          initial_probabilities, initial_acceleration_variance, fallback, keep=()):
        out = filter_outputs(z, kinds, transition, (z.shape[1],))
        return [t if not keep or k else t.narrow(0, 0, 0) for t, k in zip(out, keep or [True] * len(out))]

    native_kalmannet.register()
    native_recursion.register()


def flat(t: Tensor, batch: int, *shape: int) -> Tensor:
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
    batch_shape, points = z.shape[:-2], z.shape[-2]
    n = batch_shape.numel()
    inputs = (flat(z, n, points, 4), flat(R, n, points, 4, 4), flat(mask, n, points), flat(dt, n), flat(is_init, n))
    outputs = torch.ops.kalmanbench.filter_step(*inputs, *_state_and_tables(
        models, n, initial_acceleration_variance, fallback, previous, transition, initial_probabilities))
    result = {name: t.reshape(*batch_shape, *t.shape[1:]) for name, t in zip(_output_names(transition is not None), outputs)}
    return {**result, keys.POSTERIOR_COVARIANCE_KNOWN: all_known(result[keys.POSTERIOR_COVARIANCE].shape)}


def run_sequence(models, z: Tensor, R: Tensor, mask: Tensor, dt: Tensor, is_init: Tensor, initial_acceleration_variance: float,
                 fallback: bool, previous: dict, transition: Tensor | None = None,
                 initial_probabilities: Tensor | None = None, wanted=None) -> dict:
    """:func:`run_step` over whole sequences in one call (``kalmanbench::filter_sequence``):
    ``z [N, T, P, 4]``, ``R [N, T, P, 4, 4]``, ``mask [N, T, P]``, ``dt`` and ``is_init
    [N, T]``; the outputs ``[N, T, ...]`` (views of the operator's time-major outputs), only
    those in ``wanted`` (None: all); the others are computed but never stored over time."""
    n, imm = z.shape[0], transition is not None
    names = _output_names(imm)
    wanted = set(names if wanted is None else wanted)
    keep = [name in wanted for name in names]
    inputs = [t.contiguous() for t in (z, R, mask, dt, is_init)]  # [N, T, ...]: the operator copies tiles of them
    outputs = torch.ops.kalmanbench.filter_sequence(*inputs, *_state_and_tables(
        models, n, initial_acceleration_variance, fallback, previous, transition, initial_probabilities), keep)
    kept = {name: t.transpose(0, 1) for name, t, k in zip(names, outputs, keep) if k}
    kept[keys.POSTERIOR_COVARIANCE_KNOWN] = all_known((n, z.shape[1], 6, 6))
    return kept


def _state_and_tables(models, n: int, initial_acceleration_variance, fallback, previous, transition, initial_probabilities) -> list:
    """The operators' arguments after the inputs: the carried state and the models' tables."""
    imm, r = transition is not None, len(models)
    has_state = (keys.IMM_PROBABILITIES if imm else keys.POSTERIOR_STATE) in previous
    slots = (r,) if imm else ()
    probabilities = flat(previous[keys.IMM_PROBABILITIES], n, r) if has_state and imm else None
    state = flat(previous[keys.IMM_STATE if imm else keys.POSTERIOR_STATE], n, *slots, 6) if has_state else None
    covariance = flat(previous[keys.IMM_COVARIANCE if imm else keys.POSTERIOR_COVARIANCE], n, *slots, 6, 6) if has_state else None
    as_table = lambda t: None if t is None else t.detach().to("cpu", torch.float64).contiguous()
    kinds, turn_rates, noise_stds = zip(*(m.kernel_args() for m in models))  # the models say what they are
    noise_variances = torch.stack(noise_stds).to("cpu", torch.float64) ** 2
    return [probabilities, state, covariance, list(kinds), list(turn_rates), noise_variances, as_table(transition),
            as_table(initial_probabilities), initial_acceleration_variance, fallback]


def _output_names(imm: bool) -> list:
    """The filter operators' outputs, in order, under the schema's keys."""
    names = [keys.PRIOR_STATE, keys.PRIOR_COVARIANCE, keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.INNOVATION_RESIDUAL,
             keys.INNOVATION_COVARIANCE, keys.INNOVATION_LOG_LIKELIHOOD, keys.INNOVATION_MASK]
    return names + ([keys.IMM_PRIOR_PROBABILITIES, keys.IMM_PROBABILITIES, keys.IMM_STATE, keys.IMM_COVARIANCE] if imm else [])


def release_memory() -> None:
    """Free the idle memory the operators keep for their next call's large outputs (KalmanNet's
    training tape, a step's or a sequence's outputs): memory a caller has freed stays with the
    process until then, so that the next call of a similar size writes into pages already
    mapped instead of faulting fresh ones in."""
    if available():
        torch.ops.kalmanbench.release_memory()


def poison_memory(on: bool = True) -> bool:
    """Fill every uninitialised kernel output, the pool's memory and a sequence's scratch with
    NaN bytes from now on (``on``), so that a kernel reading memory it did not write gives NaN
    instead of a plausible number; returns the previous setting. Also set by
    ``KALMANBENCH_POISON=1`` in the environment (the tests run with it). A debugging aid: it
    costs a pass over every output."""
    if not available():
        return False
    return bool(torch.ops.kalmanbench.poison_memory(bool(on)))


def all_known(shape, device=None) -> Tensor:
    """A Kalman filter or IMM knows every entry of its covariance: one broadcast flag, no memory."""
    return torch.ones((), dtype=torch.bool, device=device).expand(shape)

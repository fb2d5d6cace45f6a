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
  both filters on the CPU (:mod:`estimators.ops.recursion`, which registers its autograd
  formula);
* ``kalmanbench::kalmannet``, ``kalmannet_train``, ``kalmannet_backward``: KalmanNet's whole
  recurrence over a sequence, its implied covariances, and its training forward and backward
  (:mod:`estimators.ops.kalmannet`, which registers the training operator's autograd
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
    >>> from estimators.ops import library
    >>> isinstance(library.available(), bool)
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

KERNELS = Path(__file__).resolve().parent.parent / "kernels"  # estimators/kernels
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
    _run_registrations()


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


_ON_LOAD: list = []


def on_load(register) -> None:
    """Call ``register()`` once the library is loaded (now, if it is): how each operator
    wrapper registers its fake implementations and autograd formulas without this loader
    importing it."""
    _ON_LOAD.append(register)
    if _loaded.cache_info().currsize and _loaded():
        register()


def _run_registrations() -> None:
    for register in _ON_LOAD:
        register()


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

"""The kernels as PyTorch operators: opcheck, the boundary's checks, the build, portability."""

import shutil
import subprocess
import warnings

import pytest
import torch

from estimators import IMM, KalmanFilter, KalmanNet, keys, rollout
from estimators.ops import library
from estimators.ops import filters
from estimators.ops import kalmannet as ops_kalmannet
from estimators.testing import random_sequence

pytestmark = pytest.mark.skipif(library.compiler() is None or not library.available(), reason="no C++ compiler here")
ops = torch.ops.kalmanbench  # loaded by library.available()


def _step_arguments(imm: bool, dtype=torch.float64, n=5, points=2, carried=True, seed=1):
    """filter_step's arguments for ``n`` tracks: a KF (one CA model) or a three-model IMM."""
    g = torch.Generator().manual_seed(seed)
    r = 3 if imm else 1
    A = torch.randn(n, points, 4, 4, generator=g, dtype=dtype)
    B = torch.randn(n, *((r,) if imm else ()), 6, 6, generator=g, dtype=dtype)
    state = torch.randn(n, *((r,) if imm else ()), 6, generator=g, dtype=dtype) if carried else None
    covariance = B @ B.mT + torch.eye(6, dtype=dtype) if carried else None
    probabilities = torch.full((n, r), 1 / r, dtype=dtype) if imm and carried else None
    transition = torch.tensor([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]], dtype=torch.float64) if imm else None
    initial = torch.full((r,), 1 / r, dtype=torch.float64) if imm else None
    return (torch.randn(n, points, 4, generator=g, dtype=dtype), A @ A.mT + torch.eye(4, dtype=dtype),
            torch.rand(n, points, generator=g) > 0.2, torch.full((n,), 0.1, dtype=dtype), torch.tensor([True] + [False] * (n - 1)),
            probabilities, state, covariance, [0, 1, 2][:r] if imm else [1], [0.0, 0.0, 0.5][:r] if imm else [0.0],
            torch.linspace(0.5, 2.0, r, dtype=torch.float64), transition, initial, 9.0, True)


def _kalmannet_arguments(train: bool, carried: bool, dtype=torch.float64, n=3, steps=4, points=2):
    knet = KalmanNet(zero_initial_gain=False).to(dtype)
    seq = random_sequence(batch=n, steps=steps, n_points=points, dtype=dtype, seed=2)
    z, mask, is_init = seq[keys.MEASUREMENT_Z], seq[keys.MEASUREMENT_MASK], seq[keys.IS_INIT][..., 0]
    transition = knet.motion.transition(seq[keys.DT])
    state = {k: torch.randn(n, d, dtype=dtype) for k, d in ops_kalmannet.KALMANNET_STATE.items()} if carried else {}
    initial = (knet.initial_hidden_q, knet.initial_hidden_sigma, knet.initial_hidden_s)
    args = ops_kalmannet._sequence_inputs(knet.gain_network, initial, knet.state_scale, z, mask, transition, is_init,
                                             z.new_zeros(n, steps, 6), state, detach=not train)
    if not train:
        args += [seq[keys.MEASUREMENT_R].contiguous(), torch.eye(6, dtype=dtype).expand(n, steps, 6, 6).contiguous()]
    return args


@pytest.mark.parametrize("carried", [False, True], ids=["fresh", "carried"])
@pytest.mark.parametrize("imm", [False, True], ids=["kf", "imm"])
def test_filter_step_passes_opcheck(imm, carried):
    torch.library.opcheck(ops.filter_step, _step_arguments(imm, carried=carried))


@pytest.mark.parametrize("n", [5, 600], ids=["one-tile", "three-tiles"])  # the sequence runs tiles of 256 tracks
@pytest.mark.parametrize("carried", [False, True], ids=["fresh", "carried"])
@pytest.mark.parametrize("imm", [False, True], ids=["kf", "imm"])
def test_filter_sequence_passes_opcheck_and_equals_the_step_loop(imm, carried, n):
    steps = [_step_arguments(imm, carried=carried, seed=seed, n=n) for seed in range(3)]
    inputs = [torch.stack([step[i] for step in steps], 1) for i in range(5)]  # [N, T, ...]; the outputs time-major
    rest = list(steps[0][5:])
    torch.library.opcheck(ops.filter_sequence, (*inputs, *rest))
    sequence = ops.filter_sequence(*inputs, *rest)
    state = rest[:3]
    for t, step in enumerate(steps):
        out = ops.filter_step(*step[:5], *state, *rest[3:])
        for whole, one in zip(sequence, out):
            torch.testing.assert_close(whole[t], one, rtol=0, atol=0)
        state = [out[9], out[10], out[11]] if imm else [None, out[2], out[3]]
    # Outputs not kept come back without steps; the kept ones are unchanged.
    keep = [k in (2, 3) for k in range(len(sequence))]
    torch.library.opcheck(ops.filter_sequence, (*inputs, *rest, keep))
    lean = ops.filter_sequence(*inputs, *rest, keep)
    for k, (whole, kept) in enumerate(zip(sequence, lean)):
        if keep[k]:
            torch.testing.assert_close(kept, whole, rtol=0, atol=0)
        else:
            assert kept.shape == (0, *whole.shape[1:])
    # No steps: empty outputs of the sequence's shapes, the carried state still checked.
    empty = ops.filter_sequence(*(t[:, :0] for t in inputs), *rest)
    assert [t.shape for t in empty] == [(0, *t.shape[1:]) for t in sequence]


@pytest.mark.parametrize("call, tracks, steps, pooled_outputs", [
    ("rollout", 3000, 30, 6),  # every output but the log-likelihood and the mask (under 2 MB)
    ("step", 12000, 1, 2),     # the covariances; a tracking pipeline's scan by scan
], ids=["sequence", "step"])
def test_large_outputs_reuse_freed_memory_and_never_share_a_live_one(call, tracks, steps, pooled_outputs):
    # The kernels' outputs of 2 MB and more come from a pool that keeps what the caller frees
    # for the next call (fresh pages' faults cost more than writing them).
    seq = random_sequence(batch=tracks, steps=steps, n_points=1, dtype=torch.float64, seed=4)
    other = random_sequence(batch=tracks, steps=steps, n_points=1, dtype=torch.float64, seed=5)
    run = (lambda kf, s: rollout(kf, s)) if call == "rollout" else (lambda kf, s: kf(s[:, 0].select(*keys.STEP_INPUT_KEYS)))
    kf = KalmanFilter()

    def pooled(td):  # (address, bytes) of each output's memory that the pool serves
        storages = [t.untyped_storage() for t in td.values(True, True)]
        return {(s.data_ptr(), s.nbytes()) for s in storages if s.nbytes() >= 2 << 20}

    with torch.no_grad():
        library.release_memory()
        first = run(kf, seq)
        expected = first.clone()
        torch.testing.assert_close(first, run(KalmanFilter(native=False), seq), rtol=1e-9, atol=1e-9)
        second = run(kf, other)  # while the first's outputs live
        assert len(pooled(first)) == pooled_outputs and len(pooled(second)) == pooled_outputs
        for address, size in pooled(first):
            assert all(address + size <= a or a + s <= address for a, s in pooled(second))
        assert (first == expected).all()  # the second call wrote nowhere near them
        memory = pooled(first)
        del first
        third = run(kf, seq)
        assert pooled(third) == memory
        assert (third == expected).all()
        library.release_memory()


@pytest.mark.parametrize("carried", [False, True], ids=["fresh", "carried"])
def test_kalmannet_operators_pass_opcheck(carried):
    args = _kalmannet_arguments(train=False, carried=carried)
    torch.library.opcheck(ops.kalmannet, [*args[:-2], None, None])
    # The implied covariances mark unknown entries NaN, which opcheck's AOT comparison (no
    # equal_nan) cannot compare; the other checks run.
    torch.library.opcheck(ops.kalmannet, args, test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    # The training operator with its registered autograd formula (gradients of the weights).
    torch.library.opcheck(ops.kalmannet_train, _kalmannet_arguments(train=True, carried=carried))


def test_kalmannet_backward_passes_opcheck():
    args = _kalmannet_arguments(train=True, carried=False)
    with torch.no_grad():
        out = ops.kalmannet_train(*args)
    weights, _, _, _, state_scale, z, updates, transition, is_init, _, _ = args
    grads = [torch.randn_like(t) for t in out[:-1]]
    backward_args = ([w.detach() for w in weights], state_scale, z, updates, transition, is_init, False, out[-3], out[-2],
                     out[-1], grads[0], grads[-2], grads[-1], grads[1:-2])
    torch.library.opcheck(ops.kalmannet_backward, backward_args)


@pytest.mark.parametrize("index, bad, message", [
    (0, lambda z: z.float(), "z must be float64 or .*|R must be Float"),
    (1, lambda R: R[:, :1], r"R must have shape \[5, 2, 4, 4\], got \[5, 1, 4, 4\]"),
    (2, lambda mask: mask.to(torch.uint8), "mask must be Bool, got Byte"),
    (3, lambda dt: dt.expand(2, 5)[0], None),  # a view of the right shape and stride is fine
    (7, lambda cov: cov.mT, "covariance must be contiguous"),
    (10, lambda noise: noise.float(), "noise_variances must be Double"),
    (8, lambda kinds: [7], "unknown model kind 7"),
    (9, lambda turn_rates: [0.0, 1.0], "1 turn_rates expected, got 2"),
], ids=["dtype-mismatch", "shape", "mask-dtype", "view-ok", "contiguity", "table-dtype", "kind", "turn-rates"])
def test_filter_step_checks_every_tensor_at_the_boundary(index, bad, message):
    args = list(_step_arguments(imm=False))
    args[index] = bad(args[index])
    if message is None:
        ops.filter_step(*args)
        return
    with pytest.raises(RuntimeError, match=message):
        ops.filter_step(*args)


def test_kalmannet_checks_weights_and_state_at_the_boundary():
    args = _kalmannet_arguments(train=False, carried=True)
    bad = list(args)
    bad[0] = [*args[0][:3], args[0][3][:, :5].contiguous(), *args[0][4:]]
    with pytest.raises(RuntimeError, match=r"weights\[3\] must have shape \[108, 36\]"):
        ops.kalmannet(*bad)
    bad = list(args)
    bad[10] = args[10][:7]
    with pytest.raises(RuntimeError, match="state is empty or has 8 tensors, got 7"):
        ops.kalmannet(*bad)
    bad = list(args)
    bad[6] = args[6].to(torch.uint8)  # updates read as bytes would be silently wrong
    with pytest.raises(RuntimeError, match="updates must be Bool"):
        ops.kalmannet(*bad)


def test_a_failed_build_warns_leaves_no_stale_lock_and_the_torch_path_runs(tmp_path, monkeypatch, capfd):
    broken = tmp_path / "filters.cpp"
    broken.write_text("this is not C++\n")
    sources = list(library.SOURCES)
    sources[[s.name for s in sources].index("filters.cpp")] = broken
    monkeypatch.setattr(library, "SOURCES", tuple(sources))
    monkeypatch.setenv("KALMANBENCH_CACHE", str(tmp_path / "cache"))
    _, build_directory, _ = library.build_target()
    build_directory.mkdir(parents=True)
    (build_directory / "lock").write_text("")  # what a killed build leaves: torch would wait on it forever
    library._loaded.cache_clear()
    try:
        with pytest.warns(UserWarning, match="native kernels unavailable.*filters.cpp"):
            assert not library.available()
        assert "building the native kernels" in capfd.readouterr().err  # the one-line notice
        assert not (build_directory / "lock").exists() and not (build_directory / "built").exists()
        seq = random_sequence(batch=2, steps=3, n_points=2, dtype=torch.float64)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("error")
            out = rollout(KalmanFilter().double(), seq)
            reference = rollout(KalmanFilter(native=False).double(), seq)
        # Without the kernel the whole-sequence scan runs: the reference step's result up to rounding.
        torch.testing.assert_close(out[keys.POSTERIOR_STATE], reference[keys.POSTERIOR_STATE], rtol=1e-10, atol=1e-10)
    finally:
        monkeypatch.undo()
        library._loaded.cache_clear()
    assert library.available()


def test_no_ctypes_in_the_package():
    import estimators

    for path in (library.KERNELS.parent).glob("*.py"):
        assert "ctypes" not in path.read_text(), f"{path.name} still binds with ctypes"
    assert estimators.ops.library.SOURCES[0].name == "ops.cpp"


CROSS = shutil.which("aarch64-linux-gnu-g++")


@pytest.mark.skipif(CROSS is None, reason="no aarch64 cross compiler (apt-get install g++-aarch64-linux-gnu)")
@pytest.mark.parametrize("source", ["filters.cpp", "recursion.cpp", "kalmannet.cpp", "kalmannet_backward.cpp"])
def test_kernels_cross_compile_for_aarch64(source, tmp_path):
    """The SIMD code is portable: it compiles for aarch64 (NEON) with the flags ops/library.py would
    use there. ops.cpp holds no SIMD code (only torch's API and the checks)."""
    flags = [*library.FLAGS, "-O1", "-mcpu=generic", "-std=c++17", "-fPIC", "-c"]  # -O1: code generation, in a second
    result = subprocess.run([CROSS, *flags, str(library.KERNELS / source), "-o", str(tmp_path / "kernel.o")],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    machine = subprocess.run(["file", str(tmp_path / "kernel.o")], capture_output=True, text=True).stdout if shutil.which("file") else ""
    assert not machine or "aarch64" in machine or "ARM" in machine


def test_machine_flags_are_per_platform(monkeypatch):
    monkeypatch.delenv("KALMANBENCH_MARCH", raising=False)
    assert library.machine_flags("x86_64") == ["-march=native"]
    assert library.machine_flags("aarch64") == library.machine_flags("arm64") == ["-mcpu=native"]
    assert library.machine_flags("riscv64") == []
    # A named instruction set instead of the CPU's own (CI's narrower SIMD level), in another cached library.
    default_name = library.build_target()[0]
    monkeypatch.setenv("KALMANBENCH_MARCH", "x86-64-v3")
    assert library.machine_flags("x86_64") == ["-march=x86-64-v3"]
    assert library.machine_flags("aarch64") == ["-mcpu=x86-64-v3"]
    assert library.build_target()[0] != default_name


def test_kernels_run_on_torchs_threads():
    """The kernels' parallel loop uses torch's intra-op pool, as many threads as it allows (a
    build without OpenMP's flag silently ran everything on one thread)."""
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert ops.parallel_threads(2) == 2
        torch.set_num_threads(1)
        assert ops.parallel_threads(2) == 1
    finally:
        torch.set_num_threads(threads)


def test_kernel_threads_come_from_torch(monkeypatch):
    """The step kernel splits large batches over torch's intra-op threads: with one thread and
    with two it gives identical outputs (each track is computed by one lane either way)."""
    args = _step_arguments(imm=True, dtype=torch.float32, n=6000, points=1)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = ops.filter_step(*args)
        torch.set_num_threads(2)
        two = ops.filter_step(*args)
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(one, two):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.slow  # inductor compiles the torch step: 20-30 s cold
@pytest.mark.parametrize("make", [lambda **kw: KalmanFilter(**kw).double(), lambda **kw: IMM(**kw).double()], ids=["kf", "imm"])
def test_estimators_run_under_torch_compile_and_equal_eager(make):
    """compile=True traces the reference (the kernels step aside while compiling)."""
    seq = random_sequence(batch=4, steps=3, n_points=2, dtype=torch.float64)
    with torch.no_grad():
        eager = rollout(make(native=False), seq)
        compiled = rollout(make(compile=True, native=False), seq)
    for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE):
        torch.testing.assert_close(compiled[key], eager[key], rtol=1e-9, atol=1e-9)


@pytest.mark.slow  # two builds' worth of compiling on two cores
def test_concurrent_first_builds_build_once(tmp_path):
    """DDP ranks or test workers starting together: one builds, the others wait for its lock
    and load the result (before the file lock, each compiled)."""
    import os
    import sys

    env = {**os.environ, "KALMANBENCH_CACHE": str(tmp_path / "cache")}
    code = "from estimators.ops import library; import sys; sys.exit(0 if library.available() else 1)"
    workers = [subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    errors = [worker.communicate(timeout=600)[1] for worker in workers]
    assert [worker.returncode for worker in workers] == [0, 0], errors
    assert sum("building the native kernels" in err for err in errors) == 1, errors

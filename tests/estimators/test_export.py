"""torch.export of every estimator's step and sequence: default arguments, a dynamic number of
tracks, and the exported program equal to the eager estimator."""

from functools import lru_cache
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from estimators import IMM, KalmanFilter, KalmanNet, RadarDetection, VisibleFace, export, keys, rollout
from estimators.equations import is_positive_definite
from estimators.testing import random_radar_sequence, random_sequence, shipped_filters

ESTIMATORS = {"KalmanFilter": KalmanFilter, "IMM": IMM, "KalmanNet": KalmanNet}
N_POINTS = 2
# Tracing the torch step takes ~13 s for the KF and ~24 s for the IMM
# on two cores; KalmanNet's takes 3 s. The IMM's export runs with the slow tests.
SLOW = pytest.mark.slow


@lru_cache(maxsize=None)
def _exported(name: str, n_points: int = N_POINTS):
    torch.manual_seed(0)
    estimator = ESTIMATORS[name]()  # the default constructor arguments
    return estimator, export.export_step(estimator, n_points=n_points)


@pytest.fixture(scope="module", params=["KalmanFilter", "KalmanNet", pytest.param("IMM", marks=SLOW)])
def exported_step(request):
    return _exported(request.param)


def _eager_step(estimator, step, state: tuple):
    """The estimator's own forward on the same inputs and state, on the torch path (the
    program traces it; the kernels agree with it to rounding, tested elsewhere)."""
    td = step.clone()
    if state:
        td.update(dict(zip(estimator.state_keys, state)))
    estimator.native = False
    try:
        with torch.no_grad():
            return estimator(td)
    finally:
        estimator.native = True


@pytest.mark.parametrize("tracks", [1, 11, 300])
def test_exported_step_equals_eager_for_any_number_of_tracks(exported_step, tracks):
    estimator, program = exported_step
    seq = random_sequence(batch=tracks, steps=2, n_points=N_POINTS, seed=tracks)
    first = export.step_inputs(seq[:, 0])
    out = program.module()(*first, *export.fresh_state(estimator, tracks))
    eager = _eager_step(estimator, seq[:, 0], ())
    names = export.StepProgram(estimator).output_keys
    for name, value in zip(names, out):
        torch.testing.assert_close(value, eager[name], rtol=1e-5, atol=1e-5, equal_nan=True, msg=f"{name}")
    # The next step continues the exported state, as a pipeline would.
    state = out[:len(estimator.state_keys)]
    second = program.module()(*export.step_inputs(seq[:, 1]), *state)
    eager_second = _eager_step(estimator, seq[:, 1], state)
    for name, value in zip(names, second):
        torch.testing.assert_close(value, eager_second[name], rtol=1e-5, atol=1e-5, equal_nan=True, msg=f"{name}")


def test_a_saved_program_loads_and_gives_the_same_outputs(exported_step, tmp_path):
    # torch.export.save refused the filters' programs while the float64 repair's branch held
    # tensor constants (an in-place fill of the start covariance, numbers turned into tensors).
    estimator, program = exported_step
    torch.export.save(program, tmp_path / "step.pt2")
    loaded = torch.export.load(tmp_path / "step.pt2")
    seq = random_sequence(batch=7, steps=1, n_points=N_POINTS, seed=2)
    inputs = (*export.step_inputs(seq[:, 0]), *export.fresh_state(estimator, 7))
    for saved, original in zip(loaded.module()(*inputs), program.module()(*inputs)):
        torch.testing.assert_close(saved, original, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("measurement", [RadarDetection, VisibleFace], ids=["raw-detections", "visible-face"])
def test_a_filter_with_a_measurement_models_context_exports_and_saves(measurement, tmp_path):
    # The model's context (the sensor pose) is an input after is_init, before the state.
    estimator = KalmanFilter(measurement=measurement())
    program = export.export_step(estimator, n_points=2)
    torch.export.save(program, tmp_path / "step.pt2")
    loaded = torch.export.load(tmp_path / "step.pt2").module()
    if measurement is RadarDetection:
        seq = random_radar_sequence(batch=6, steps=5, n_points=2, seed=4)
    else:
        seq = random_sequence(batch=6, steps=5, n_points=2, seed=4)
        seq[keys.MEASUREMENT_SENSOR_POSE] = torch.zeros(6, 5, 2, 3)
    state, states = export.fresh_state(estimator, 6), []
    for t in range(5):
        out = loaded(*export.step_inputs(seq[:, t], estimator), *state)
        state = out[:len(estimator.state_keys)]
        states.append(out[export.StepProgram(estimator).output_keys.index(keys.POSTERIOR_STATE)])
    with torch.no_grad():
        eager = rollout(KalmanFilter(measurement=measurement(), native=False), seq)[keys.POSTERIOR_STATE]
    torch.testing.assert_close(torch.stack(states, 1), eager, rtol=1e-5, atol=1e-4)


def test_exported_program_has_no_validation_or_python_branches_on_data(exported_step):
    """Data-dependent checks run outside: the graph holds no assertion on values (only the
    track count's range), and runs where eager validation would have refused (dt < 0)."""
    estimator, program = exported_step
    seq = random_sequence(batch=4, steps=1, n_points=N_POINTS, seed=1)[:, 0]
    z, R, mask, dt, is_init = export.step_inputs(seq)
    out = program.module()(z, R, mask, torch.full_like(dt, -1.0), is_init, *export.fresh_state(estimator, 4))
    assert out[export.StepProgram(estimator).output_keys.index(keys.POSTERIOR_STATE)].shape == (4, 6)
    with pytest.raises(ValueError, match="dt"):
        seq[keys.DT] = torch.full_like(dt, -1.0)
        seq[keys.IS_INIT] = torch.zeros_like(seq[keys.IS_INIT])
        seq.update(dict(zip(estimator.state_keys, out[:len(estimator.state_keys)])))
        estimator(seq)


def _recorded_window() -> TensorDict:
    """Two steps whose points' R span sixteen decades (a random sequence's R scaled by 1e-8 to
    1e7), on which the IMM's float32 CA-model covariance is not factorable after the second
    step: the float64 repair is needed."""
    stored = torch.load(Path(__file__).parent / "data" / "imm_float32_unfactorable_window.pt")
    window = TensorDict({tuple(k.split("/")) if "/" in k else k: v for k, v in stored.items()}, batch_size=[1, 2])
    return torch.cat([window, window], 0)  # two tracks


def _program_rollout(run, estimator, window) -> dict:
    state, per_step = export.fresh_state(estimator, window.shape[0]), []
    for t in range(window.shape[1]):
        out = run(*export.step_inputs(window[:, t]), *state)
        state = out[:len(estimator.state_keys)]
        per_step.append(dict(zip(export.StepProgram(estimator).output_keys, out)))
    return {k: torch.stack([step[k] for step in per_step], 1) for k in per_step[0]}


def test_the_programs_float64_repair_equals_the_estimators():
    """Traced, the float64 repair is a torch.cond (no data-dependent Python): on the recorded
    window it gives what the estimator's own repair gives (run here as the graph would,
    through torch.compile's eager backend)."""
    imm, window = IMM(native=False), _recorded_window()
    with torch.no_grad():
        program = _program_rollout(torch.compile(export.StepProgram(imm), backend="eager", fullgraph=True), imm, window)
        eager = rollout(imm, window)
        unrepaired = rollout(IMM(native=False, float64_fallback=False), window)
    assert not is_positive_definite(unrepaired[keys.IMM_COVARIANCE]).all()  # the case is real
    assert is_positive_definite(program[keys.IMM_COVARIANCE]).all()
    for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.IMM_COVARIANCE):
        torch.testing.assert_close(program[key], eager[key], rtol=1e-6, atol=1e-6)
    _, kf_program = _exported("KalmanFilter")
    assert any("cond" in str(node.target) for node in kf_program.graph.nodes), "the repair is not in the graph"


@SLOW
def test_the_exported_imm_repairs_the_recorded_window():
    imm, window = IMM(), _recorded_window()
    _, program = _exported("IMM", n_points=window[keys.MEASUREMENT_Z].shape[-2])
    imm.native = False
    with torch.no_grad():
        exported = _program_rollout(program.module(), imm, window)
        eager = rollout(imm, window)
    for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.IMM_COVARIANCE):
        torch.testing.assert_close(exported[key], eager[key], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", ["KalmanNet", pytest.param("KalmanFilter", marks=SLOW), pytest.param("IMM", marks=SLOW)])
def test_exported_sequence_equals_rollout(name):
    torch.manual_seed(0)
    estimator = ESTIMATORS[name]()
    steps = 3
    program = export.export_sequence(estimator, steps=steps, n_points=N_POINTS)
    seq = random_sequence(batch=9, steps=steps, n_points=N_POINTS, seed=4)
    out = program.module()(*export.step_inputs(seq), *export.fresh_state(estimator, 9))
    estimator.native = False
    with torch.no_grad():
        eager = rollout(estimator, seq)
    for key, value in zip(export.SequenceProgram(estimator).output_keys, out):
        torch.testing.assert_close(value, eager[key], rtol=1e-4, atol=1e-4, equal_nan=True, msg=f"{key}")


# Every filter and measurement model, as a pipeline deploys it: exported, saved, loaded in a
# fresh Python that imports torch alone (not this project), run for several steps on another
# number of tracks than it was traced with, and equal to the eager filter.
DEPLOYED = shipped_filters()
# Tracing takes 2-22 s each on two cores (benchmarks/bench_export.py); two cases run by default.
QUICK = {("KF", "float32"), ("KalmanNet", "float64")}
DTYPES = {"float32": torch.float32, "float64": torch.float64}

_FRESH_PROCESS = """
import sys, torch
folder = sys.argv[1]
case = torch.load(folder + "/inputs.pt")
program = torch.export.load(folder + "/step.pt2").module()
state, outputs = case["state"], []
for step in case["steps"]:
    out = program(*step, *state)
    state = out[:case["n_state"]]
    outputs.append(out)
torch.save(outputs, folder + "/outputs.pt")
"""


def _deployed_cases():
    for name in DEPLOYED:
        for dtype in DTYPES:
            marks = () if (name, dtype) in QUICK else (SLOW,)
            yield pytest.param(name, dtype, id=f"{name}-{dtype}", marks=marks)


@pytest.mark.parametrize("name,dtype", list(_deployed_cases()))
def test_a_saved_program_runs_in_a_fresh_process_as_the_eager_filter(name, dtype, tmp_path):
    import subprocess
    import sys

    torch.manual_seed(0)
    estimator = DEPLOYED[name]().to(DTYPES[dtype])
    torch.export.save(export.export_step(estimator, n_points=N_POINTS, dtype=DTYPES[dtype]), tmp_path / "step.pt2")
    seq = export.example_sequence(estimator, N_POINTS, steps=4, dtype=DTYPES[dtype], tracks=5, seed=7)
    steps = [export.step_inputs(seq[:, t], estimator) for t in range(4)]
    torch.save({"steps": steps, "state": export.fresh_state(estimator, 5, DTYPES[dtype]),
                "n_state": len(estimator.state_keys)}, tmp_path / "inputs.pt")
    subprocess.run([sys.executable, "-c", _FRESH_PROCESS, str(tmp_path)], check=True, timeout=300)
    outputs = torch.load(tmp_path / "outputs.pt")
    estimator.native = False  # the program traced the torch reference
    with torch.no_grad():
        eager = rollout(estimator, seq)
    # float32: the saved graph may fuse or order the same operations otherwise; float64 keeps ~1e-12.
    tolerance = dict(rtol=1e-5, atol=1e-4) if dtype == "float32" else dict(rtol=1e-10, atol=1e-10)
    for index, key in enumerate(export.StepProgram(estimator).output_keys):
        got = torch.stack([out[index] for out in outputs], 1)
        assert got.dtype == eager[key].dtype, key
        torch.testing.assert_close(got, eager[key], equal_nan=True, msg=f"{key}", **tolerance)

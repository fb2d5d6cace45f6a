"""torch.export of every estimator's step and sequence: default arguments, a dynamic number of
tracks, and the exported program equal to the eager estimator."""

import pytest
import torch
from tensordict import TensorDict

from estimators import IMM, ConstantAcceleration, KalmanFilter, KalmanNet, export, keys, rollout
from estimators.testing import random_sequence

ESTIMATORS = {"KalmanFilter": KalmanFilter, "IMM": IMM, "KalmanNet": KalmanNet}
N_POINTS = 2


@pytest.fixture(scope="module", params=list(ESTIMATORS), ids=list(ESTIMATORS))
def exported_step(request):
    torch.manual_seed(0)
    estimator = ESTIMATORS[request.param]()  # the default constructor arguments
    return estimator, export.export_step(estimator, n_points=N_POINTS)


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


@pytest.mark.parametrize("tracks", [2, 11, 300])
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


def test_exported_program_has_no_validation_or_python_branches_on_data(exported_step):
    """Data-dependent checks run outside: the graph holds no assertion on values (only the
    track count's range), and runs where eager validation would have refused (dt < 0)."""
    estimator, program = exported_step
    seq = random_sequence(batch=4, steps=1, n_points=N_POINTS, seed=1)[:, 0]
    z, R, mask, dt, is_init = export.step_inputs(seq)
    out = program.module()(z, R, mask, torch.full_like(dt, -1.0), is_init, *export.fresh_state(estimator, 4))
    assert out[0].shape == (4, 6)
    with pytest.raises(ValueError, match="dt"):
        seq[keys.DT] = torch.full_like(dt, -1.0)
        seq[keys.IS_INIT] = torch.zeros_like(seq[keys.IS_INIT])
        seq.update(dict(zip(estimator.state_keys, out[:len(estimator.state_keys)])))
        estimator(seq)


def test_exported_float32_step_repairs_unfactorable_tracks_as_eager_does():
    """The float64 repair is in the graph (a torch.cond): the case of the kernel's fallback test,
    a diffuse correlated prior meeting precise correlated points."""
    g = torch.Generator().manual_seed(0)
    batch = 400
    A, B = torch.randn(batch, 2, 4, 4, generator=g), torch.randn(batch, 6, 6, generator=g)
    R = 10 ** (-8 + 4 * torch.rand(batch, 1, 1, 1, generator=g)) * (A @ A.mT + 0.01 * torch.eye(4))
    step = TensorDict({
        keys.MEASUREMENT_Z: 1e-3 * torch.randn(batch, 2, 4, generator=g), keys.MEASUREMENT_R: R,
        keys.MEASUREMENT_MASK: torch.ones(batch, 2, dtype=torch.bool), keys.DT: torch.full((batch,), 0.07),
        keys.IS_INIT: torch.zeros(batch, 1, dtype=torch.bool)}, batch_size=[batch])
    state = (torch.zeros(batch, 6), 1e4 * (B @ B.mT / 6 + 1e-3 * torch.eye(6)))
    kf = KalmanFilter(motion=ConstantAcceleration(), native=False)
    program = export.export_step(kf, n_points=2)
    out = dict(zip(export.StepProgram(kf).output_keys, program.module()(*export.step_inputs(step), *state)))
    unrepaired = KalmanFilter(float64_fallback=False, native=False)
    with torch.no_grad():
        eager = kf(step.clone().update(dict(zip(kf.state_keys, state))))
        broken = unrepaired(step.clone().update(dict(zip(kf.state_keys, state))))
    from estimators.linalg import is_positive_definite

    assert (~is_positive_definite(broken[keys.POSTERIOR_COVARIANCE])).sum() > 0  # the case is real
    torch.testing.assert_close(out[keys.POSTERIOR_COVARIANCE], eager[keys.POSTERIOR_COVARIANCE], rtol=1e-6, atol=1e-9)
    assert is_positive_definite(out[keys.POSTERIOR_COVARIANCE]).all()


@pytest.mark.parametrize("name", ["KalmanNet", pytest.param("KalmanFilter", marks=pytest.mark.slow),
                                  pytest.param("IMM", marks=pytest.mark.slow)])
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

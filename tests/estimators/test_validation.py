"""Bad input gets a ValueError that names the key and what was expected."""

import pytest
import torch

from estimators import IMM, ConstantAcceleration, KalmanFilter, keys
from estimators.testing import random_sequence


def _step(t=1, **changes):
    seq = random_sequence(batch=3, steps=3, n_points=2, seed=0)
    out = KalmanFilter()(seq[:, 0].select(*keys.STEP_INPUT_KEYS))
    step = seq[:, t].select(*keys.STEP_INPUT_KEYS)
    step.update(out.select(*KalmanFilter.state_keys))
    for key, fn in changes.items():
        key = getattr(keys, key)
        step.set(key, fn(step.get(key)), inplace=False)
    return step


@pytest.mark.parametrize(
    "key, change, message",
    [
        ("MEASUREMENT_Z", lambda z: z[..., :3], r"\('measurement', 'z'\).*expected \[\*B, P, 4\]"),
        ("MEASUREMENT_R", lambda R: R[..., :3, :3], r"\('measurement', 'R'\).*expected \(3, 2, 4, 4\)"),
        ("DT", lambda dt: dt[:, None], r"'dt'.*expected \(3,\)"),
        ("IS_INIT", lambda i: i[:, 0], r"'is_init'.*expected \(3, 1\)"),
        ("MEASUREMENT_MASK", lambda m: m.float(), r"\('measurement', 'mask'\).*expected torch.bool"),
    ],
    ids=["z-shape", "R-shape", "dt-shape", "is_init-shape", "mask-dtype"],
)
def test_wrong_shapes_and_dtypes_are_named(key, change, message):
    step = _step(**{key: change})
    with pytest.raises(ValueError, match=message):
        KalmanFilter()(step)


def _set(tensor, index, value):
    tensor = tensor.clone()
    tensor[index] = value
    return tensor


def test_non_finite_z_at_a_real_point():
    step = _step(MEASUREMENT_Z=lambda z: _set(z, (0, 0, 1), float("nan")), MEASUREMENT_MASK=lambda m: _set(m, (0, 0), True))
    with pytest.raises(ValueError, match=r"\('measurement', 'z'\).*non-finite"):
        KalmanFilter()(step)


def test_non_finite_z_at_padding_is_fine():
    step = _step(MEASUREMENT_Z=lambda z: _set(z, (0, 1), float("nan")), MEASUREMENT_MASK=lambda m: _set(m, (0, 1), False))
    out = KalmanFilter()(step)
    assert torch.isfinite(out[keys.POSTERIOR_STATE]).all()


@pytest.mark.parametrize("R", [torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0])), torch.tensor(
    [[1.0, 2.0, 0, 0], [2.0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])], ids=["negative", "indefinite"])
def test_R_not_positive_definite(R):
    step = _step(MEASUREMENT_R=lambda old: _set(old, (1, 0), R), MEASUREMENT_MASK=lambda m: _set(m, (1, 0), True))
    with pytest.raises(ValueError, match=r"\('measurement', 'R'\).*positive definite"):
        KalmanFilter()(step)


def test_R_not_symmetric():
    asym = torch.eye(4)
    asym[0, 1] = 0.5
    step = _step(MEASUREMENT_R=lambda old: _set(old, (1, 0), asym), MEASUREMENT_MASK=lambda m: _set(m, (1, 0), True))
    with pytest.raises(ValueError, match=r"\('measurement', 'R'\).*symmetric"):
        KalmanFilter()(step)


@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan")], ids=["zero", "negative", "nan"])
def test_dt_must_be_positive_on_continuing_steps(dt):
    step = _step(DT=lambda old: _set(old, 2, dt))
    with pytest.raises(ValueError, match=r"'dt'.*> 0"):
        KalmanFilter()(step)


def test_dt_is_ignored_where_a_track_starts():
    step = _step(DT=lambda old: _set(old, 2, 0.0), IS_INIT=lambda i: _set(i, (2, 0), True),
                 MEASUREMENT_MASK=lambda m: _set(m, (2, 0), True))
    KalmanFilter()(step)


def test_continuing_track_without_state():
    step = _step().exclude(keys.POSTERIOR_STATE)
    with pytest.raises(ValueError, match=r"\('posterior', 'state'\).*previous step"):
        KalmanFilter()(step)


def test_starting_a_track_without_a_point():
    step = _step(t=0, MEASUREMENT_MASK=lambda m: _set(m, 1, False))
    with pytest.raises(ValueError, match=r"\('measurement', 'mask'\).*is_init"):
        KalmanFilter()(step)


def test_missing_key():
    with pytest.raises(ValueError, match=r"\('measurement', 'R'\).*missing"):
        KalmanFilter()(_step().exclude(keys.MEASUREMENT_R))


@pytest.mark.parametrize("transition, message", [
    ([[0.9, 0.2], [0.1, 0.9]], "rows must sum to 1"),
    ([[1.1, -0.1], [0.5, 0.5]], ">= 0"),
    ([[1.0]], r"expected \(2, 2\)"),
], ids=["rows", "negative", "shape"])
def test_transition_matrix(transition, message):
    with pytest.raises(ValueError, match=f"transition.*{message}"):
        IMM(models=[ConstantAcceleration(), ConstantAcceleration()], transition=transition)


def test_validation_can_be_switched_off():
    step = _step(DT=lambda old: _set(old, 2, -1.0))
    KalmanFilter(validate=False)(step)  # the hot path trusts its input


# The carried state (scan by scan in the step's tensordict, or rollout's ``state=``) is checked
# like the step inputs, on the tracks that read it.

def _nan_first(x):
    x = x.clone()
    x.view(-1)[0] = float("nan")
    return x


def _asymmetric(P):
    P = P.clone()
    P[..., 0, 1] += 1.0
    return P


def _indefinite(P):
    return P - 2 * torch.linalg.eigvalsh(P)[..., -1:, None] * torch.eye(6)


CARRIED = [
    ("KF", "POSTERIOR_STATE", _nan_first, "non-finite carried state"),
    ("KF", "POSTERIOR_COVARIANCE", _nan_first, "non-finite carried state"),
    ("KF", "POSTERIOR_COVARIANCE", _asymmetric, "not symmetric"),
    ("KF", "POSTERIOR_COVARIANCE", _indefinite, "not positive definite"),
    ("IMM", "IMM_COVARIANCE", _indefinite, "not positive definite"),
    ("IMM", "IMM_PROBABILITIES", lambda p: p * 2, "probabilities"),
]


def _carried(kind: str):
    estimator = KalmanFilter() if kind == "KF" else IMM()
    seq = random_sequence(batch=3, steps=4, n_points=2, seed=1)
    with torch.no_grad():
        state = estimator(seq[:, 0].select(*keys.STEP_INPUT_KEYS)).select(*estimator.state_keys)
    return estimator, seq, state


@pytest.mark.parametrize("kind, key, corrupt, message", CARRIED, ids=[f"{k}-{c.__name__.strip('_')}-{key}" for k, key, c, _ in CARRIED])
def test_a_bad_carried_state_is_named_scan_by_scan_and_in_rollout(kind, key, corrupt, message):
    from estimators import rollout

    estimator, seq, state = _carried(kind)
    key = getattr(keys, key)
    state.set(key, corrupt(state.get(key)))
    pattern = rf"{key!r}".replace("(", r"\(").replace(")", r"\)") + f".*{message}"
    with pytest.raises(ValueError, match=pattern):
        estimator(seq[:, 1].select(*keys.STEP_INPUT_KEYS).update(state))
    with pytest.raises(ValueError, match=pattern):
        rollout(estimator, seq[:, 1:], state=state)
    # A track that starts afresh does not read the state: no error for it.
    fresh = seq[:, 1].select(*keys.STEP_INPUT_KEYS).update(state)
    fresh.set(keys.IS_INIT, torch.ones_like(fresh.get(keys.IS_INIT)))
    fresh.set(keys.MEASUREMENT_MASK, torch.ones_like(fresh.get(keys.MEASUREMENT_MASK)))
    estimator(fresh)
    # Off for speed with the other checks.
    type(estimator)(validate=False)(seq[:, 1].select(*keys.STEP_INPUT_KEYS).update(state))


def test_a_healthy_carried_state_passes_in_float32_and_float64():
    for dtype in (torch.float32, torch.float64):
        for kind in ("KF", "IMM"):
            estimator, seq, state = _carried(kind)
            estimator = estimator.to(dtype)
            seq = seq.apply(lambda t: t.to(dtype) if t.is_floating_point() else t)
            with torch.no_grad():
                state = estimator(seq[:, 0].select(*keys.STEP_INPUT_KEYS)).select(*estimator.state_keys)
                estimator(seq[:, 1].select(*keys.STEP_INPUT_KEYS).update(state))

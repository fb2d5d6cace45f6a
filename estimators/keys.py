"""The one schema every estimator reads and writes (see docs/design.md, "The schema").

One step of a batch of tracks has batch dims ``[*B]``; a sequence has ``[*B, T]``.
State is 6-D ``(x, y, vx, vy, ax, ay)``; a measurement point is 4-D ``(x, y, vx, vy)`` by
default, or whatever the estimator's measurement model (:mod:`estimators.measurements`)
says: ``n`` components, and its per-point context under ``("measurement", ...)`` keys.
Every nested key lives here, once, as a constant; code never spells a key twice.

Example:
    >>> import torch
    >>> from estimators import keys
    >>> spec = keys.step_input_spec(batch_shape=(3,), n_points=2)
    >>> td = spec.zero()
    >>> td[keys.MEASUREMENT_Z].shape
    torch.Size([3, 2, 4])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite, Unbounded

STATE_DIM = 6
MEASUREMENT_DIM = 4
STATE_NAMES = ("x", "y", "vx", "vy", "ax", "ay")
MEASUREMENT_NAMES = STATE_NAMES[:MEASUREMENT_DIM]
POSITION = slice(0, 2)
VELOCITY = slice(2, 4)
ACCELERATION = slice(4, 6)
OBSERVED = slice(0, MEASUREMENT_DIM)  # H = [I_4 0]: the measurement observes these states

# --- inputs --------------------------------------------------------------------------
MEASUREMENT_Z = ("measurement", "z")  # [*B, P, n] (n = 4 for the default model)
MEASUREMENT_R = ("measurement", "R")  # [*B, P, n, n]
MEASUREMENT_MASK = ("measurement", "mask")  # [*B, P] bool: which points are real
# [*B] int, optional: how many velocity directions the step's points inform (0-2; a single
# detection's Doppler informs the radial one only). A step's NIS has 2 + rank degrees of
# freedom; absent means 2 (all of the 4-D measurement informative).
MEASUREMENT_VELOCITY_RANK = ("measurement", "velocity_rank")
# [*B, P, 3] the radar's pose (x, y, yaw) in the tracking frame, per point: the context of a
# raw detection (estimators.measurements.RadarDetection).
MEASUREMENT_SENSOR_POSE = ("measurement", "sensor_pose")
DT = "dt"  # [*B] seconds since the track's previous step
IS_INIT = "is_init"  # [*B, 1] bool: this step starts a track (torchrl's convention)

TARGET_STATE = ("target", "state")  # [*B, 6] ground truth
TARGET_MASK = ("target", "mask")  # [*B, 6] bool: which components of it are known
TARGET_RANGE = ("target", "range")  # [*B] distance ego -> object, for the loss weight
# Which steps are real: false at the padded tail of a short window. Absent means all real.
STEP_MASK = "step_mask"  # [*B] bool

# --- outputs shared by every estimator ------------------------------------------------
PRIOR_STATE = ("prior", "state")  # [*B, 6] after predict
PRIOR_COVARIANCE = ("prior", "covariance")  # [*B, 6, 6]
POSTERIOR_STATE = ("posterior", "state")  # [*B, 6] after all of the step's updates
POSTERIOR_COVARIANCE = ("posterior", "covariance")  # [*B, 6, 6]
# Which 6x6 entries of the posterior covariance the estimator actually knows. Classical
# filters know all of them; KalmanNet cannot know the acceleration block and says so.
POSTERIOR_COVARIANCE_KNOWN = ("posterior", "covariance_known")  # [*B, 6, 6] bool
INNOVATION_RESIDUAL = ("innovation", "residual")  # [*B, P, 4] nu of each sequential update
INNOVATION_COVARIANCE = ("innovation", "covariance")  # [*B, P, 4, 4] S of each update
INNOVATION_LOG_LIKELIHOOD = ("innovation", "log_likelihood")  # [*B, P] log N(nu; 0, S)
# Which of the P updates happened: a masked point, or the point a track was initialised
# from, has no innovation. NIS is computed over these only.
INNOVATION_MASK = ("innovation", "mask")  # [*B, P] bool
# A fixed-interval smoother's estimate from the whole sequence (rollout(..., smooth=True)).
SMOOTHED_STATE = ("smoothed", "state")  # [*B, 6]
SMOOTHED_COVARIANCE = ("smoothed", "covariance")  # [*B, 6, 6]
SMOOTHED_IMM_PROBABILITIES = ("smoothed", "imm_probabilities")  # [*B, r] the IMM smoother's mode probabilities

# --- estimator-owned recurrent state (never on the module) -----------------------------
IMM_PROBABILITIES = ("imm", "probabilities")  # [*B, r] mode probabilities mu after update
IMM_STATE = ("imm", "state")  # [*B, r, 6] model-matched posterior states
IMM_COVARIANCE = ("imm", "covariance")  # [*B, r, 6, 6] model-matched posterior covariances
IMM_PRIOR_PROBABILITIES = ("imm", "prior_probabilities")  # [*B, r] c-bar (predicted mu)

# --- KalmanNet (estimators/kalmannet.py) ---------------------------------------------
# The three GRU hidden states (architecture #2): vec(Q) [*B, 36], vec(Sigma) [*B, 36],
# vec(S) [*B, 16] for m = 6, n = 4.
KALMANNET_HIDDEN_Q = ("kalmannet", "hidden_q")
KALMANNET_HIDDEN_SIGMA = ("kalmannet", "hidden_sigma")
KALMANNET_HIDDEN_S = ("kalmannet", "hidden_s")
# What features F1-F4 of the next update need, all as of the last *update* (a missed step
# or masked point leaves them as they are): x^+ after it, x^+ before it, its prior x^-,
# and its measurement z. [*B, 6], [*B, 6], [*B, 6], [*B, 4].
KALMANNET_LAST_POSTERIOR = ("kalmannet", "last_posterior")
KALMANNET_PREVIOUS_POSTERIOR = ("kalmannet", "previous_posterior")
KALMANNET_LAST_PRIOR = ("kalmannet", "last_prior")
KALMANNET_LAST_MEASUREMENT = ("kalmannet", "last_measurement")
# The learned gain of each sequential update, [*B, P, 6, 4] (zero where no update).
KALMANNET_GAIN = ("kalmannet", "gain")
# [*B] bool: the posterior covariance's known block (the 4x4 observed block HKR, after
# symmetrising) is positive definite. False where it is not, and where nothing is known.
KALMANNET_COVARIANCE_VALID = ("kalmannet", "covariance_valid")
# [*B, P] bool: the update's implied S = (I - HK)^-1 R is positive definite (False where
# no update happened); where False the log-likelihood is NaN.
KALMANNET_INNOVATION_VALID = ("kalmannet", "innovation_valid")

# --- the oracle's (estimators.oracle) -----------------------------------------------------
ORACLE_ACCELERATION = ("oracle", "acceleration")  # [*B, 2] the true acceleration at the last step

STEP_INPUT_KEYS = (MEASUREMENT_Z, MEASUREMENT_R, MEASUREMENT_MASK, DT, IS_INIT)
COMMON_OUTPUT_KEYS = (
    PRIOR_STATE,
    PRIOR_COVARIANCE,
    POSTERIOR_STATE,
    POSTERIOR_COVARIANCE,
    POSTERIOR_COVARIANCE_KNOWN,
    INNOVATION_RESIDUAL,
    INNOVATION_COVARIANCE,
    INNOVATION_LOG_LIKELIHOOD,
    INNOVATION_MASK,
)
INNOVATION_KEYS = (INNOVATION_RESIDUAL, INNOVATION_COVARIANCE, INNOVATION_LOG_LIKELIHOOD)  # one entry per point


def unbounded_spec(shape: Sequence[int], dtype, device) -> Unbounded:
    """A real-valued leaf spec of exactly ``shape``."""
    return Unbounded(shape=torch.Size(shape), dtype=dtype, device=device)


def binary_spec(shape: Sequence[int], device) -> Binary:
    """A bool leaf spec of exactly ``shape`` (torchrl wants n = 0 for a scalar flag)."""
    shape = torch.Size(shape)
    return Binary(n=shape[-1] if len(shape) else 0, shape=shape, dtype=torch.bool, device=device)


def step_input_spec(
    batch_shape: Sequence[int],
    n_points: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    measurement=None,
) -> Composite:
    """The spec of one step's inputs for ``batch_shape`` tracks with up to ``n_points`` points.

    ``measurement`` (a :class:`~estimators.measurements.MeasurementModel`, default the 4-D
    ``(x, y, vx, vy)``) sets the measurement's dimension and adds its context keys."""
    b = tuple(batch_shape)
    n = MEASUREMENT_DIM if measurement is None else measurement.dim
    context = {} if measurement is None else measurement.context_spec_shapes(b, n_points)
    return Composite(
        {
            MEASUREMENT_Z: unbounded_spec((*b, n_points, n), dtype, device),
            MEASUREMENT_R: unbounded_spec((*b, n_points, n, n), dtype, device),
            MEASUREMENT_MASK: binary_spec((*b, n_points), device),
            DT: unbounded_spec(b, dtype, device),
            IS_INIT: binary_spec((*b, 1), device),
            **{key: unbounded_spec(shape, dtype, device) for key, shape in context.items()},
        },
        shape=torch.Size(b),
        device=device,
    )


def output_spec(
    batch_shape: Sequence[int],
    n_points: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    state: Composite | dict | None = None,
    measurement_dim: int = MEASUREMENT_DIM,
) -> Composite:
    """The spec of one step's outputs: the shared keys plus the estimator's own ``state``.

    Args:
        batch_shape: the track batch dims ``[*B]``.
        n_points: P, the number of measurement points per step.
        dtype: floating dtype of the estimator.
        device: where the tensors live.
        state: extra leaf specs keyed by nested key (the estimator's recurrent state).
        measurement_dim: n, the dimension of a measurement (and so of each innovation).
    """
    b = tuple(batch_shape)
    n, m = measurement_dim, STATE_DIM
    leaves = {
        PRIOR_STATE: unbounded_spec((*b, m), dtype, device),
        PRIOR_COVARIANCE: unbounded_spec((*b, m, m), dtype, device),
        POSTERIOR_STATE: unbounded_spec((*b, m), dtype, device),
        POSTERIOR_COVARIANCE: unbounded_spec((*b, m, m), dtype, device),
        POSTERIOR_COVARIANCE_KNOWN: binary_spec((*b, m, m), device),
        INNOVATION_RESIDUAL: unbounded_spec((*b, n_points, n), dtype, device),
        INNOVATION_COVARIANCE: unbounded_spec((*b, n_points, n, n), dtype, device),
        INNOVATION_LOG_LIKELIHOOD: unbounded_spec((*b, n_points), dtype, device),
        INNOVATION_MASK: binary_spec((*b, n_points), device),
    }
    leaves.update(dict(state or {}))
    return Composite(leaves, shape=torch.Size(b), device=device)


def spec_mismatches(spec: Composite, td: TensorDictBase) -> list[str]:
    """Every leaf of ``spec`` that ``td`` lacks or holds with another shape or dtype.

    torchrl's ``spec.is_in`` broadcasts shapes and raises on some mismatches; this names
    each problem exactly, which is what a schema error message needs.
    """
    problems = []
    for key in spec.keys(include_nested=True, leaves_only=True):
        leaf = spec[key]
        value = td.get(key, None)
        if value is None:
            problems.append(f"missing key {key!r}")
        elif value.shape != leaf.shape:
            problems.append(f"key {key!r}: shape {tuple(value.shape)}, expected {tuple(leaf.shape)}")
        elif value.dtype != leaf.dtype:
            problems.append(f"key {key!r}: dtype {value.dtype}, expected {leaf.dtype}")
    return problems

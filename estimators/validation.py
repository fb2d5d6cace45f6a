"""Cheap checks of one step's inputs, with errors that name the key and what was expected.

Every estimator runs them in ``forward`` unless it was built with ``validate=False`` (the
hot path of a benchmark or a trusted pipeline).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from estimators import keys


# The dtypes the estimators compute in (half precision cannot hold a covariance's condition).
SUPPORTED_DTYPES = (torch.float32, torch.float64)


def _fail(key, message: str):
    raise ValueError(f"key {key!r}: {message}")


def _symmetric(matrices, rtol: float, atol: float) -> bool:
    """``torch.allclose(M, Mᵀ)`` on the off-diagonal pairs only: a whole sequence's R is millions
    of small matrices, and comparing every entry with its transpose costs several full copies."""
    upper = torch.triu_indices(matrices.shape[-1], matrices.shape[-1], 1, device=matrices.device)
    above, below = matrices[..., upper[0], upper[1]], matrices[..., upper[1], upper[0]]
    return bool(((above - below).abs() <= atol + rtol * below.abs()).all())


def check_step_inputs(td: TensorDictBase, state_keys: Sequence = (), measurement=None) -> None:
    """Raise ``ValueError`` naming the key if one step's inputs break the schema.

    Checks presence, shapes and dtypes of the step keys; finite ``z`` at real points; a
    symmetric positive definite ``R`` at real points; ``dt > 0`` and finite on steps that
    continue a track with a point (``>= 0`` on steps without one: padding, a pure
    prediction); at least one real point on steps that do; and, where any track
    continues, the estimator's recurrent ``state_keys`` from the previous step. With a
    ``measurement`` model, ``z`` has its dimension and its context keys must be present,
    ``[*B, P, k]`` and finite at real points.
    """
    n = keys.MEASUREMENT_DIM if measurement is None else measurement.dim
    for key in keys.STEP_INPUT_KEYS:
        if td.get(key, None) is None:
            _fail(key, f"missing; one step needs {[k for k in keys.STEP_INPUT_KEYS]}")
    z, R, mask = td.get(keys.MEASUREMENT_Z), td.get(keys.MEASUREMENT_R), td.get(keys.MEASUREMENT_MASK)
    dt, is_init = td.get(keys.DT), td.get(keys.IS_INIT)
    if z.ndim < 2 or z.shape[-1] != n:
        model = "" if measurement is None else f" ({type(measurement).__name__}: {', '.join(measurement.names)})"
        _fail(keys.MEASUREMENT_Z, f"shape {tuple(z.shape)}, expected [*B, P, {n}]{model}")
    batch, n_points = z.shape[:-2], z.shape[-2]
    if z.dtype not in SUPPORTED_DTYPES:
        _fail(keys.MEASUREMENT_Z, f"dtype {z.dtype}, expected one of the supported dtypes {[str(d) for d in SUPPORTED_DTYPES]}; "
              "cast the inputs (e.g. td.float())")
    expected = {
        keys.MEASUREMENT_R: ((*batch, n_points, n, n), z.dtype),
        keys.MEASUREMENT_MASK: ((*batch, n_points), torch.bool),
        keys.DT: (tuple(batch), z.dtype),
        keys.IS_INIT: ((*batch, 1), torch.bool),
    }
    for key, shape in (measurement.context_spec_shapes(batch, n_points).items() if measurement is not None else ()):
        if td.get(key, None) is None:
            _fail(key, f"missing; {type(measurement).__name__} needs it per point, shape {shape}")
        expected[key] = (shape, z.dtype)
    for key, (shape, dtype) in expected.items():
        value = td.get(key)
        if tuple(value.shape) != tuple(shape):
            _fail(key, f"shape {tuple(value.shape)}, expected {tuple(shape)} (z has {tuple(z.shape)})")
        if value.dtype != dtype:
            _fail(key, f"dtype {value.dtype}, expected {dtype}")
    for key in (keys.MEASUREMENT_Z, *(measurement.context_keys if measurement is not None else ())):
        if not torch.isfinite(td.get(key)[mask]).all():
            _fail(key, "non-finite value at a real (unmasked) point")
    real_R = R[mask]
    if real_R.numel():
        if not torch.isfinite(real_R).all():
            _fail(keys.MEASUREMENT_R, "non-finite value at a real (unmasked) point")
        if not _symmetric(real_R, rtol=1e-5, atol=1e-8 * real_R.abs().amax().item()):
            _fail(keys.MEASUREMENT_R, "not symmetric at a real point; expected a covariance")
        if (torch.linalg.cholesky_ex(real_R).info != 0).any():
            _fail(keys.MEASUREMENT_R, "not positive definite at a real point; expected a covariance")
    starts = is_init[..., 0]
    continues = ~starts
    if continues.any():
        # A step without points is a pure prediction: dt = 0 there (a padded step) is harmless.
        updates = continues & mask.any(-1)
        dt_u, dt_c = dt[updates], dt[continues]
        if not (torch.isfinite(dt_c).all() and (dt_c >= 0).all() and (dt_u > 0).all()):
            _fail(keys.DT, "must be finite, > 0 on steps that continue a track with a point and >= 0 on steps without "
                  f"points, got min {dt_c.min().item()}")
        for key in state_keys:
            if td.get(key, None) is None:
                _fail(key, "missing: a track continues (is_init false) but the estimator's state from "
                      "the previous step is absent; start every track with is_init true, or use rollout()")
        check_carried_state(td, state_keys, continues)
    if starts.any() and not mask[starts].any(-1).all():
        _fail(keys.MEASUREMENT_MASK, "a step with is_init true has no real point to start the track from")


# Carried state entries that are covariances (symmetric positive definite per track and
# model) and mode probabilities (in [0, 1], summing to one per track).
COVARIANCE_STATE_KEYS = (keys.POSTERIOR_COVARIANCE, keys.IMM_COVARIANCE)
PROBABILITY_STATE_KEYS = (keys.IMM_PROBABILITIES,)


def check_carried_state(state, state_keys: Sequence, continues: torch.Tensor) -> None:
    """Raise ``ValueError`` naming the key if the state a step continues from is unusable.

    ``state`` holds the estimator's recurrent ``state_keys`` (a tensordict or a mapping),
    ``[*B, ...]``; ``continues`` ``[*B]`` marks the tracks that read it (is_init false). On
    those: every entry finite; a covariance symmetric (relative tolerance 1e-4: float32's
    symmetrised products) and positive definite (factored in float64, so a float32 covariance
    the filter's float64 repair made is accepted); mode probabilities in [0, 1] summing to 1.
    A track that turns NaN from a bad carried state would otherwise do so silently.
    """
    batch = tuple(continues.shape)
    for key in state_keys:
        value = state.get(key, None)
        if value is None:
            continue
        if tuple(value.shape[:len(batch)]) != batch:
            _fail(key, f"carried state of shape {tuple(value.shape)}, expected the step's batch {batch} first")
        used = value[continues]
        if not used.numel():
            continue
        if not torch.isfinite(used).all():
            _fail(key, "non-finite carried state on a track that continues (is_init false)")
        if key in COVARIANCE_STATE_KEYS:
            scale = used.abs().amax().item()
            if not _symmetric(used, rtol=1e-4, atol=1e-6 * scale):
                _fail(key, "carried covariance not symmetric on a track that continues; expected a covariance")
            if (torch.linalg.cholesky_ex(used.double()).info != 0).any():
                _fail(key, "carried covariance not positive definite on a track that continues; expected a covariance")
        if key in PROBABILITY_STATE_KEYS:
            tolerance = 1e-3 if used.dtype == torch.float32 else 1e-8
            if (used < -tolerance).any() or (used > 1 + tolerance).any() or ((used.sum(-1) - 1).abs() > tolerance).any():
                _fail(key, "carried mode probabilities outside [0, 1] or not summing to 1 on a track that continues")

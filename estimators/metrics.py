"""The paper's metrics as a torchmetrics ``Metric``, so they reduce correctly across processes.

Definitions (docs/design.md, "Metrics"): per-component error ``x̃ = x − x̂``; MAE = mean
``|x̃|``; σ = standard deviation of the signed error ``x̃`` (population, ddof 0); RMSE per
quantity = ``sqrt(mean(x̃² + ỹ²))`` for position, velocity and acceleration; NEES ``x̃ᵀP⁻¹x̃``
on the 4-D position+velocity block (and its position and velocity parts) against the
two-sided 95% χ² interval of 4 (2) dof; covariance volume ``sqrt(det P_pv)``.

Innovation whiteness: the time-average autocorrelation of each step's whitened innovation
(``L⁻¹ν``, ``S = LLᵀ``; the fused one, or the step's first update's for other measurement
models) at lags 1-10 steps, ``innovation_autocorrelation_lag{k}``, and its mean over the lags:
near 0 for a filter whose innovations are white (Bar-Shalom, Li, Kirubarajan 2001, §5.4.2).

NIS is per step, after the step's updates: the step's points fused by their information
(``R̄ = (Σ R_j⁻¹)⁻¹``, ``z̄ = R̄ Σ R_j⁻¹ z_j``, one update equal to the b sequential ones of a
linear filter) against the prior, ``ν = z̄ − H x⁻``, ``S = H P⁻ Hᵀ + R̄``, judged with the
degrees of freedom the measurement informs (``2 + velocity_rank``: a single detection's
Doppler leaves the tangential velocity uninformed). The per-update NIS of each sequential
update is kept as ``nis_update_*``. With a measurement model other than ``(x, y, vx, vy)``
(raw detections, positions; :mod:`estimators.measurements`) the step's NIS is the sum of its
updates' NIS, with ``n`` degrees of freedom per update: sequential innovations are
independent under a correct model.

Everything is masked: padded steps (``step_mask``), unknown target components
(``("target", "mask")``), covariance entries the estimator does not know
(``("posterior", "covariance_known")``) and updates that did not happen
(``("innovation", "mask")``).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchmetrics import Metric

from estimators import keys
from estimators.equations import fused_measurement
from estimators.measurements import PositionVelocity

WHITENESS_LAGS = 10  # the innovation autocorrelation's lags, in steps
QUANTITIES = {"position": keys.POSITION, "velocity": keys.VELOCITY, "acceleration": keys.ACCELERATION}
PV = slice(0, 4)  # position+velocity block


def chi2_interval(dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided ``probability`` interval of the χ² distribution with ``dof`` degrees of freedom.

    Inverts the regularised lower incomplete gamma function ``P(dof/2, x/2)`` by bisection in
    float64 (no scipy needed).

    Example:
        >>> [round(v, 3) for v in chi2_interval(4)]
        [0.484, 11.143]
    """
    if dof < 1:
        raise ValueError(f"dof must be >= 1, got {dof}")
    if not 0 < probability < 1:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    tail = (1 - probability) / 2
    a = torch.tensor(dof / 2, dtype=torch.float64)

    def quantile(q: float) -> float:
        lo, hi = 0.0, max(10.0, 10.0 * dof)
        while torch.special.gammainc(a, torch.tensor(hi / 2, dtype=torch.float64)) < q:
            hi *= 2
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if torch.special.gammainc(a, torch.tensor(mid / 2, dtype=torch.float64)) < q:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    return quantile(tail), quantile(1 - tail)


def whiten(residual: Tensor, covariance: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``L⁻¹ r`` (``C = L Lᵀ``), ``log sqrt(det C)`` and where C was positive definite."""
    cholesky, info = torch.linalg.cholesky_ex(covariance)
    ok = info == 0
    eye = torch.eye(covariance.shape[-1], dtype=covariance.dtype, device=covariance.device)
    cholesky = torch.where(ok[..., None, None], cholesky, eye)
    whitened = torch.linalg.solve_triangular(cholesky, residual.unsqueeze(-1), upper=False).squeeze(-1)
    return whitened, torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1), ok


def mahalanobis(residual: Tensor, covariance: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``rᵀC⁻¹r``, ``log sqrt(det C)`` and where C was positive definite."""
    whitened, log_volume, ok = whiten(residual, covariance)
    return whitened.square().sum(-1), log_volume, ok


class EstimationMetrics(Metric):
    """RMSE, MAE, σ, NEES, NIS and covariance volume over masked ``[*B, T]`` rollouts.

    ``update(td)`` takes one tensordict holding the estimator's outputs (see
    :func:`~estimators.rollout.rollout`) and the targets; ``compute()`` returns a flat dict
    of floats. With ``keep_traces`` the per-step values are kept (in step order of the
    updates, flattened over the batch) for single-scenario plots.

    Args:
        probability: coverage of the χ² consistency interval (default 0.95).
        keep_traces: keep per-step traces (position/velocity squared error, NEES, NIS,
            log covariance volume); they are concatenated across processes.
        measurement: the estimator's 4-D measurement model where it is not the default
            ``(x, y, vx, vy)`` (e.g. ``VisibleFace``): the step's NIS is then taken against
            ``h`` of the prior, linearised there.

    Example:
        >>> from estimators import KalmanFilter, rollout
        >>> from estimators.testing import random_sequence
        >>> seq = random_sequence(batch=4, steps=30)
        >>> metric = EstimationMetrics()
        >>> metric.update(rollout(KalmanFilter(), seq).update(seq))
        >>> sorted(metric.compute())[:3]
        ['acceleration_rmse', 'covariance_volume_geomean', 'innovation_autocorrelation_lag1']
    """

    full_state_update = False

    def __init__(self, probability: float = 0.95, keep_traces: bool = False, measurement=None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.probability = probability
        self.keep_traces = keep_traces
        # A 4-D model other than (x, y, vx, vy) (VisibleFace): the step's NIS is linearised at the prior.
        self.measurement = None if measurement is None or type(measurement) is PositionVelocity else measurement
        # NEES and NIS are both on the 4-D position+velocity block: one interval serves both.
        self.interval = chi2_interval(4, probability)
        self.intervals = {dof: chi2_interval(dof, probability) for dof in (1, 2, 3, 4)}
        f64 = torch.float64
        zeros6 = torch.zeros(6, dtype=f64)
        self.add_state("component_count", zeros6.clone(), dist_reduce_fx="sum")
        self.add_state("abs_error_sum", zeros6.clone(), dist_reduce_fx="sum")
        self.add_state("error_sum", zeros6.clone(), dist_reduce_fx="sum")
        self.add_state("squared_error_sum", zeros6.clone(), dist_reduce_fx="sum")
        for name in QUANTITIES:
            self.add_state(f"{name}_count", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
            self.add_state(f"{name}_squared_sum", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
        for name in ("nees", "nees_position", "nees_velocity", "nis", "nis_update", "volume"):
            self.add_state(f"{name}_count", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
            self.add_state(f"{name}_sum", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
            self.add_state(f"{name}_failed", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
            self.add_state(f"{name}_inside", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
        self.add_state("nis_dof_sum", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
        for name in ("cross", "left", "right", "pairs"):  # the whitened innovations' autocorrelation, per lag
            self.add_state(f"whiteness_{name}", torch.zeros(WHITENESS_LAGS, dtype=f64), dist_reduce_fx="sum")
        if keep_traces:
            for name in ("trace_position_se", "trace_velocity_se", "trace_nees", "trace_nis", "trace_log_volume"):
                self.add_state(name, [], dist_reduce_fx="cat")

    @classmethod
    def for_estimator(cls, estimator, **kwargs) -> "EstimationMetrics":
        """The metric for ``estimator``'s outputs: told its measurement model where that is a
        4-D one (the step's NIS is then taken against its ``h``)."""
        model = getattr(estimator, "measurement", None)
        return cls(measurement=model if model is not None and model.dim == keys.MEASUREMENT_DIM else None, **kwargs)

    def update(self, td: TensorDictBase) -> None:  # type: ignore[override]
        f64 = torch.float64
        batch = td.batch_size
        step_mask = td.get(keys.STEP_MASK, None)
        step_mask = torch.ones(batch, dtype=torch.bool, device=td.device) if step_mask is None else step_mask.bool()
        target = td.get(keys.TARGET_STATE).to(f64)
        target_known = td.get(keys.TARGET_MASK).bool() & step_mask[..., None]
        estimate = td.get(keys.POSTERIOR_STATE).to(f64)
        error = torch.where(target_known, target - estimate, torch.zeros_like(target))
        over_batch = tuple(range(len(batch)))
        self.component_count += target_known.sum(over_batch).to(f64)
        self.error_sum += error.sum(over_batch)
        self.abs_error_sum += error.abs().sum(over_batch)
        self.squared_error_sum += error.square().sum(over_batch)
        per_step = {}
        for name, part in QUANTITIES.items():
            both = target_known[..., part].all(-1)
            squared = error[..., part].square().sum(-1)
            getattr(self, f"{name}_count").add_(both.sum())
            getattr(self, f"{name}_squared_sum").add_(squared[both].sum())
            per_step[name] = torch.where(both, squared, torch.full_like(squared, float("nan")))

        # NEES on the position+velocity block (and its two parts) where the target and the block are known.
        covariance = td.get(keys.POSTERIOR_COVARIANCE).to(f64)[..., PV, PV]
        known = td.get(keys.POSTERIOR_COVARIANCE_KNOWN, None)
        block_known = torch.ones(batch, dtype=torch.bool, device=td.device) if known is None else known[..., PV, PV].all((-1, -2))
        covariance = torch.where(block_known[..., None, None], covariance, torch.eye(4, dtype=f64, device=td.device))
        nees, log_volume, positive = mahalanobis(error[..., PV], covariance)
        volume_valid = step_mask & block_known
        nees_valid = volume_valid & target_known[..., PV].all(-1)
        self._accumulate("nees", nees, nees_valid & positive, (nees_valid & ~positive).sum(), self.interval)
        for name, part in (("nees_position", keys.POSITION), ("nees_velocity", keys.VELOCITY)):
            value, _, ok = mahalanobis(error[..., part], covariance[..., part, part])
            self._accumulate(name, value, nees_valid & ok, (nees_valid & ~ok).sum(), self.intervals[2])
        self._accumulate("volume", log_volume, volume_valid & positive, (volume_valid & ~positive).sum(), None)

        # Per-update NIS over the sequential updates that happened.
        residual = td.get(keys.INNOVATION_RESIDUAL).to(f64)
        innovation_cov = td.get(keys.INNOVATION_COVARIANCE).to(f64)
        updated = td.get(keys.INNOVATION_MASK).bool() & step_mask[..., None]
        n = residual.shape[-1]
        eye = torch.eye(n, dtype=f64, device=td.device)
        nis_update, _, update_positive = mahalanobis(residual, torch.where(updated[..., None, None], innovation_cov, eye))
        self._accumulate("nis_update", nis_update, updated & update_positive, (updated & ~update_positive).sum(),
                         self._interval(n))

        # Per-step NIS: the step's updated points fused into one measurement, against the prior
        # (needs the measurement and the prior beside the outputs; left out where absent). A
        # measurement other than (x, y, vx, vy) cannot be fused linearly: there the step's NIS
        # is the sum of its sequential updates' (independent innovations: n per update dof).
        white = None  # each step's whitened innovation, for the whiteness test
        if n != keys.MEASUREMENT_DIM:
            counted_updates = updated & update_positive
            nis = torch.where(counted_updates, nis_update, 0.0).sum(-1)
            nis_ok = (updated == counted_updates).all(-1)
            dof = (n * counted_updates.sum(-1)).to(f64)
            # The step's first update: independent of the next step's under a correct model.
            first = updated.to(torch.int8).argmax(-1, keepdim=True)
            whitened, _, _ = whiten(residual, torch.where(updated[..., None, None], innovation_cov, eye))
            white = whitened.gather(-2, first[..., None].expand(*first.shape, n)).squeeze(-2)
        elif td.get(keys.MEASUREMENT_Z, None) is not None and td.get(keys.PRIOR_STATE, None) is not None:
            nis, nis_ok, dof, white = step_nis(td, updated, self.measurement)
        else:
            nis = dof = torch.zeros(batch, dtype=f64, device=td.device)
            nis_ok = torch.zeros(batch, dtype=torch.bool, device=td.device)
        is_init = td.get(keys.IS_INIT, None)
        # A track's first step has no prediction to test: its prior is its own first point.
        nis_valid = updated.any(-1) & (True if is_init is None else ~is_init[..., 0].bool())
        self._accumulate("nis", nis, nis_valid & nis_ok, (nis_valid & ~nis_ok).sum(), None)
        counted = nis_valid & nis_ok & torch.isfinite(nis)
        self.nis_dof_sum.add_(dof[counted].sum())
        for d in dof[counted].unique().tolist():
            lo, hi = self._interval(int(d))
            self.nis_inside.add_((counted & (dof == d) & (nis >= lo) & (nis <= hi)).sum())
        if white is not None and len(batch) >= 1:
            self._accumulate_whiteness(torch.where(counted[..., None], white, 0.0), counted)

        if self.keep_traces:
            nan = float("nan")
            self.trace_position_se.append(per_step["position"][step_mask])
            self.trace_velocity_se.append(per_step["velocity"][step_mask])
            self.trace_nees.append(torch.where(nees_valid & positive, nees, nan)[step_mask])
            self.trace_nis.append(torch.where(counted, nis, nan)[step_mask])
            self.trace_log_volume.append(torch.where(volume_valid & positive, log_volume, nan)[step_mask])

    def _accumulate_whiteness(self, white: Tensor, valid: Tensor) -> None:
        """Bar-Shalom's time-average autocorrelation of the whitened innovations ``w [*B, T, d]``
        (Bar-Shalom, Li, Kirubarajan 2001, §5.4.2): per lag k, ``Σ w_tᵀ w_{t+k}`` and the two
        sums of squares over the pairs of steps ``(t, t+k)`` of one row where both have one."""
        steps = white.shape[-2]
        for lag in range(1, min(WHITENESS_LAGS, steps - 1) + 1):
            pair = valid[..., :-lag] & valid[..., lag:]
            a, b = white[..., :-lag, :], white[..., lag:, :]
            self.whiteness_cross[lag - 1] += (a * b).sum(-1)[pair].sum()
            self.whiteness_left[lag - 1] += a.square().sum(-1)[pair].sum()
            self.whiteness_right[lag - 1] += b.square().sum(-1)[pair].sum()
            self.whiteness_pairs[lag - 1] += pair.sum()

    def _interval(self, dof: int) -> tuple[float, float]:
        """The two-sided χ² interval of ``dof`` degrees of freedom (cached)."""
        if dof not in self.intervals:
            self.intervals[dof] = chi2_interval(dof, self.probability)
        return self.intervals[dof]

    def _accumulate(self, name: str, values: Tensor, valid: Tensor, failed: Tensor, interval) -> None:
        # A covariance with NaN entries factorises "successfully" into NaNs: count it as failed.
        finite = torch.isfinite(values)
        failed = failed + (valid & ~finite).sum()
        valid = valid & finite
        getattr(self, f"{name}_count").add_(valid.sum())
        getattr(self, f"{name}_sum").add_(values[valid].sum())
        getattr(self, f"{name}_failed").add_(failed)
        if interval is not None:
            inside = valid & (values >= interval[0]) & (values <= interval[1])
            getattr(self, f"{name}_inside").add_(inside.sum())

    def compute(self) -> dict[str, float]:
        nan = float("nan")

        def ratio(num: Tensor, den: Tensor) -> float:
            return (num / den).item() if den > 0 else nan

        result = {}
        for name in QUANTITIES:
            mean_squared = ratio(getattr(self, f"{name}_squared_sum"), getattr(self, f"{name}_count"))
            result[f"{name}_rmse"] = mean_squared**0.5 if mean_squared == mean_squared else nan
        for i, component in enumerate(keys.STATE_NAMES):
            n = self.component_count[i]
            mae = ratio(self.abs_error_sum[i], n)
            mean_sq = ratio(self.squared_error_sum[i], n)
            result[f"mae_{component}"] = mae
            mean = ratio(self.error_sum[i], n)
            result[f"mean_error_{component}"] = mean  # the bias
            result[f"sigma_{component}"] = max(mean_sq - mean * mean, 0.0) ** 0.5 if n > 0 else nan
        for name in ("nees", "nees_position", "nees_velocity", "nis", "nis_update"):
            result[f"{name}_mean"] = ratio(getattr(self, f"{name}_sum"), getattr(self, f"{name}_count"))
            result[f"{name}_inside_95"] = ratio(getattr(self, f"{name}_inside"), getattr(self, f"{name}_count"))
            result[f"{name}_not_positive_definite"] = getattr(self, f"{name}_failed").item()
        result["nis_dof_mean"] = ratio(self.nis_dof_sum, self.nis_count)  # the mean a consistent filter's NIS has
        # Near 0 for white innovations (the std of each lag's value about 1/sqrt(pairs x dof)).
        scale = (self.whiteness_left * self.whiteness_right).sqrt()
        correlation = torch.where(scale > 0, self.whiteness_cross / scale.clamp_min(1e-300), float("nan"))
        for lag in range(1, WHITENESS_LAGS + 1):
            result[f"innovation_autocorrelation_lag{lag}"] = correlation[lag - 1].item()
        result["innovation_autocorrelation_mean"] = correlation.nanmean().item()
        mean_log_volume = ratio(self.volume_sum, self.volume_count)
        result["covariance_volume_geomean"] = math.exp(mean_log_volume) if mean_log_volume == mean_log_volume else nan
        return result

    def traces(self) -> dict[str, Tensor]:
        """The per-step traces (``keep_traces=True``), each a 1-D float64 tensor."""
        if not self.keep_traces:
            raise RuntimeError("EstimationMetrics(keep_traces=True) is needed for traces()")

        def cat(values) -> Tensor:
            if isinstance(values, Tensor):
                return values
            return torch.cat(values) if values else torch.zeros(0, dtype=torch.float64)

        return {
            "position_squared_error": cat(self.trace_position_se),
            "velocity_squared_error": cat(self.trace_velocity_se),
            "nees": cat(self.trace_nees),
            "nis": cat(self.trace_nis),
            "log_covariance_volume": cat(self.trace_log_volume),
        }


def step_nis(td: TensorDictBase, updated: Tensor, measurement=None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-step NIS of the updated points fused (:func:`fused_measurement`) against the prior:
    ``ν = z̄ − H x⁻``, ``S = H P⁻ Hᵀ + R̄`` with ``H = [I₄ 0]``, or with a 4-D ``measurement``
    model ``ν = z̄ − h(x⁻)`` and ``H`` its Jacobian at the prior (its context from the step's
    first point).

    Returns ``(nis, ok, dof, whitened)``, each ``[*B]`` but ``whitened [*B, 4]`` (``L⁻¹ ν``,
    ``S = L Lᵀ``): ``ok`` where the prior's observed block and ``S`` are known and positive
    definite; ``dof = 2 + velocity_rank`` (4 without the key).
    """
    f64 = torch.float64
    z, R = td.get(keys.MEASUREMENT_Z).to(f64), td.get(keys.MEASUREMENT_R).to(f64)
    fused_z, fused_R, _ = fused_measurement(z, R, updated)
    if measurement is None:
        predicted = td.get(keys.PRIOR_STATE).to(f64)[..., keys.OBSERVED]
        prior_cov = td.get(keys.PRIOR_COVARIANCE).to(f64)[..., keys.OBSERVED, keys.OBSERVED]
    else:
        state, covariance = td.get(keys.PRIOR_STATE).to(f64), td.get(keys.PRIOR_COVARIANCE).to(f64)
        context = {k: td.get(k)[..., 0, :].to(f64) for k in measurement.context_keys}
        safe = torch.nan_to_num(state)
        predicted, H = measurement.h(safe, context), measurement.jacobian(safe, context)
        prior_cov = H @ torch.nan_to_num(covariance) @ H.mT
        prior_cov = torch.where(torch.isfinite(covariance).all((-1, -2))[..., None, None], prior_cov, float("nan"))
        predicted = torch.where(torch.isfinite(state).all(-1, keepdim=True), predicted, float("nan"))
    finite = torch.isfinite(prior_cov).all((-1, -2)) & torch.isfinite(predicted).all(-1)
    eye = torch.eye(4, dtype=f64, device=z.device)
    innovation_cov = torch.where(finite[..., None, None], prior_cov + fused_R, eye)
    whitened, _, positive = whiten(torch.nan_to_num(fused_z - predicted), innovation_cov)
    nis = whitened.square().sum(-1)
    rank = td.get(keys.MEASUREMENT_VELOCITY_RANK, None)
    dof = torch.full_like(nis, 4.0) if rank is None else 2.0 + rank.to(f64).clamp(0, 2)
    return nis, finite & positive, dof, whitened

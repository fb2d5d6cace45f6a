"""The paper's metrics as a torchmetrics ``Metric``, so they reduce correctly across processes.

Definitions (DESIGN.md, "Metrics"): per-component error ``x̃ = x − x̂``; MAE = mean ``|x̃|``;
σ = standard deviation of ``|x̃|`` (population, ddof 0); RMSE per quantity =
``sqrt(mean(x̃² + ỹ²))`` for position, velocity and acceleration; NEES ``x̃ᵀP⁻¹x̃`` and NIS
``νᵀS⁻¹ν`` on the 4-D position+velocity block, each judged against the two-sided 95% χ²
interval of its dof; covariance volume ``sqrt(det P_pv)``.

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


def mahalanobis(residual: Tensor, covariance: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``rᵀC⁻¹r``, ``log sqrt(det C)`` and where C was positive definite."""
    cholesky, info = torch.linalg.cholesky_ex(covariance)
    ok = info == 0
    eye = torch.eye(covariance.shape[-1], dtype=covariance.dtype, device=covariance.device)
    cholesky = torch.where(ok[..., None, None], cholesky, eye)
    whitened = torch.linalg.solve_triangular(cholesky, residual.unsqueeze(-1), upper=False).squeeze(-1)
    log_volume = torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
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

    Example:
        >>> from estimators import KalmanFilter, rollout
        >>> from estimators.testing import random_sequence
        >>> seq = random_sequence(batch=4, steps=30)
        >>> metric = EstimationMetrics()
        >>> metric.update(rollout(KalmanFilter(), seq).update(seq))
        >>> sorted(metric.compute())[:3]
        ['acceleration_rmse', 'covariance_volume_geomean', 'mae_ax']
    """

    full_state_update = False

    def __init__(self, probability: float = 0.95, keep_traces: bool = False, **kwargs) -> None:
        super().__init__(**kwargs)
        self.probability = probability
        self.keep_traces = keep_traces
        # NEES and NIS are both on the 4-D position+velocity block: one interval serves both.
        self.interval = chi2_interval(4, probability)
        f64 = torch.float64
        zeros6 = torch.zeros(6, dtype=f64)
        self.add_state("component_count", zeros6.clone(), dist_reduce_fx="sum")
        self.add_state("abs_error_sum", zeros6.clone(), dist_reduce_fx="sum")
        self.add_state("squared_error_sum", zeros6.clone(), dist_reduce_fx="sum")
        for name in QUANTITIES:
            self.add_state(f"{name}_count", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
            self.add_state(f"{name}_squared_sum", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
        for name in ("nees", "nis", "volume"):
            self.add_state(f"{name}_count", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
            self.add_state(f"{name}_sum", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
            self.add_state(f"{name}_failed", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
        self.add_state("nees_inside", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
        self.add_state("nis_inside", torch.zeros((), dtype=f64), dist_reduce_fx="sum")
        if keep_traces:
            for name in ("trace_position_se", "trace_velocity_se", "trace_nees", "trace_nis", "trace_log_volume"):
                self.add_state(name, [], dist_reduce_fx="cat")

    def update(self, td: TensorDictBase) -> None:  # type: ignore[override]
        f64 = torch.float64
        batch = td.batch_size
        step_mask = td.get(keys.STEP_MASK, None)
        step_mask = torch.ones(batch, dtype=torch.bool, device=td.device) if step_mask is None else step_mask.bool()
        target = td.get(keys.TARGET_STATE).to(f64)
        target_known = td.get(keys.TARGET_MASK).bool() & step_mask[..., None]
        estimate = td.get(keys.POSTERIOR_STATE).to(f64)
        error = torch.where(target_known, target - estimate, torch.zeros_like(target))
        self.component_count += target_known.sum(tuple(range(len(batch)))).to(f64)
        self.abs_error_sum += error.abs().sum(tuple(range(len(batch))))
        self.squared_error_sum += error.square().sum(tuple(range(len(batch))))
        per_step = {}
        for name, part in QUANTITIES.items():
            both = target_known[..., part].all(-1)
            squared = error[..., part].square().sum(-1)
            getattr(self, f"{name}_count").add_(both.sum())
            getattr(self, f"{name}_squared_sum").add_(squared[both].sum())
            per_step[name] = torch.where(both, squared, torch.full_like(squared, float("nan")))

        # NEES on the position+velocity block where the target and the block are known.
        covariance = td.get(keys.POSTERIOR_COVARIANCE).to(f64)[..., PV, PV]
        known = td.get(keys.POSTERIOR_COVARIANCE_KNOWN, None)
        block_known = torch.ones(batch, dtype=torch.bool, device=td.device) if known is None else known[..., PV, PV].all((-1, -2))
        covariance = torch.where(block_known[..., None, None], covariance, torch.eye(4, dtype=f64, device=td.device))
        nees, log_volume, positive = mahalanobis(error[..., PV], covariance)
        volume_valid = step_mask & block_known
        nees_valid = volume_valid & target_known[..., PV].all(-1)
        self._accumulate("nees", nees, nees_valid & positive, (nees_valid & ~positive).sum(), self.interval)
        self._accumulate("volume", log_volume, volume_valid & positive, (volume_valid & ~positive).sum(), None)

        # NIS over the updates that happened.
        residual = td.get(keys.INNOVATION_RESIDUAL).to(f64)
        innovation_cov = td.get(keys.INNOVATION_COVARIANCE).to(f64)
        updated = td.get(keys.INNOVATION_MASK).bool() & step_mask[..., None]
        eye4 = torch.eye(4, dtype=f64, device=td.device)
        nis, _, nis_positive = mahalanobis(residual, torch.where(updated[..., None, None], innovation_cov, eye4))
        self._accumulate("nis", nis, updated & nis_positive, (updated & ~nis_positive).sum(), self.interval)

        if self.keep_traces:
            nan = float("nan")
            self.trace_position_se.append(per_step["position"][step_mask])
            self.trace_velocity_se.append(per_step["velocity"][step_mask])
            self.trace_nees.append(torch.where(nees_valid & positive, nees, nan)[step_mask])
            # One NIS per step: the mean over the step's updates (NaN where none happened).
            n_updates = (updated & nis_positive).sum(-1)
            nis_mean = torch.where(updated & nis_positive, nis, 0.0).sum(-1) / n_updates.clamp_min(1)
            self.trace_nis.append(torch.where(n_updates > 0, nis_mean, nan)[step_mask])
            self.trace_log_volume.append(torch.where(volume_valid & positive, log_volume, nan)[step_mask])

    def _accumulate(self, name: str, values: Tensor, valid: Tensor, failed: Tensor, interval) -> None:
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
            result[f"sigma_{component}"] = max(mean_sq - mae * mae, 0.0) ** 0.5 if n > 0 else nan
        result["nees_mean"] = ratio(self.nees_sum, self.nees_count)
        result["nees_inside_95"] = ratio(self.nees_inside, self.nees_count)
        result["nees_not_positive_definite"] = self.nees_failed.item()
        result["nis_mean"] = ratio(self.nis_sum, self.nis_count)
        result["nis_inside_95"] = ratio(self.nis_inside, self.nis_count)
        result["nis_not_positive_definite"] = self.nis_failed.item()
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

"""The R test: what the fused measurement's error is, per aspect, beside what the models say.

For every step with a point and a known true state of a moving target, the fused point's
position error ``e = z̄ − p`` (``p`` the true centre) is written in the line-of-sight frame
(radial: along ``u``, from the sensor to the centre, positive away from the sensor;
tangential: ``u`` turned by +90°). The steps are binned by aspect, the angle between ``u`` and
the target's heading (0°: it drives away and the sensor sees its rear; 90°: its side; 180°: its
front). Per bin: the measured mean and standard deviations of ``e``; the offset a
measurement model predicts, ``h(x) − p`` (the visible face of a nominal box), and the mean and
standard deviations of what it leaves, ``z̄ − h(x)``; and the standard deviations ``R̄`` gives
(the converter's, and scaled as the visible-face row uses it). A white, zero-mean R is right
where the measured mean is near 0 and the standard deviations match R's.
:func:`nees_by_aspect` says where a filter's NEES comes from, in the same bins.

Example:
    >>> import torch
    >>> from estimators import PositionVelocity, keys
    >>> from estimators.testing import random_sequence
    >>> seq = random_sequence(batch=16, steps=20, n_points=2, dtype=torch.float64)
    >>> seq[keys.MEASUREMENT_SENSOR_POSE] = torch.zeros(16, 20, 2, 3, dtype=torch.float64)  # a sensor at the origin
    >>> table = aspect_table([seq], PositionVelocity())
    >>> len(table["bins"]), table["bins"][0]["aspect_deg"]
    (6, '0-30')
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from tensordict import TensorDictBase
from torch import Tensor

from estimators import keys
from estimators.equations import fused_measurement
from estimators.metrics import mahalanobis
from estimators.rollout import rollout
from recipes.motion_fit import MIN_SPEED  # the speed above which the heading is defined
from recipes.noise_fit import known_truth
from recipes.paper import four_digits, markdown_table

ASPECT_BINS = (0, 30, 60, 90, 120, 150, 180)  # degrees


def _sight(truth: Tensor, pose: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per step: the aspect (degrees, the angle between the line of sight and the heading), the
    line of sight ``u``, the range and the speed, from the true state ``[..., 6]`` and the sensor pose."""
    sight = truth[..., :2] - pose[..., :2]
    distance = torch.linalg.vector_norm(sight, dim=-1)
    u = sight / distance.clamp_min(torch.finfo(sight.dtype).tiny)[..., None]
    speed = torch.linalg.vector_norm(truth[..., 2:4], dim=-1)
    heading = truth[..., 2:4] / speed.clamp_min(torch.finfo(sight.dtype).tiny)[..., None]
    return torch.rad2deg(torch.acos((u * heading).sum(-1).clamp(-1, 1))), u, distance, speed


@torch.no_grad()
def nees_by_aspect(estimator, batches: Iterable[TensorDictBase]) -> dict:
    """Where a filter's NEES (position and velocity, 4 dof) comes from: per aspect bin, over
    every real step of a moving target with a known true state, the steps, the mean and the
    median NEES and the bin's share of the NEES summed over all steps; and overall, the mean,
    the median and the share of that sum that the 5% largest values carry (a tail: a few
    unsettled tracks, or one aspect the model gets wrong)."""
    aspects, values = [], []
    for batch in batches:
        out = rollout(estimator, batch)
        truth = batch.get(keys.TARGET_STATE).double()
        error = (truth - out.get(keys.POSTERIOR_STATE).double())[..., :4]
        nees, _, ok = mahalanobis(error, out.get(keys.POSTERIOR_COVARIANCE).double()[..., :4, :4])
        aspect, _, _, speed = _sight(truth, batch.get(keys.MEASUREMENT_SENSOR_POSE)[..., 0, :].double())
        use = batch.get(keys.STEP_MASK) & known_truth(batch, 4) & (speed >= MIN_SPEED) & ok
        aspects.append(aspect[use])
        values.append(nees[use])
    aspect, nees = torch.cat(aspects), torch.cat(values)
    if not len(nees):
        raise ValueError("nees_by_aspect: no step with a known true state of a moving target")
    total, bins = float(nees.sum()), []
    for low, high in zip(ASPECT_BINS[:-1], ASPECT_BINS[1:]):
        inside = (aspect >= low) & ((aspect < high) | (high == ASPECT_BINS[-1]))
        row = {"aspect_deg": f"{low}-{high}", "count": int(inside.sum())}
        if row["count"]:
            part = nees[inside]
            row.update(mean=float(part.mean()), median=float(part.median()), share=float(part.sum()) / total)
        bins.append(row)
    largest = nees.sort(descending=True).values[: max(1, len(nees) // 20)]
    return {"bins": bins, "mean": float(nees.mean()), "median": float(nees.median()), "top_5_percent_share": float(largest.sum()) / total}


def aspect_table(batches: Iterable[TensorDictBase], model, position_scale: float = 1.0) -> dict:
    """The per-aspect statistics above over ``batches`` (each needing the true state and, for a
    model with a context, ``("measurement", "sensor_pose")``); ``position_scale`` the factor on
    R̄'s position block the model is used with."""
    columns: dict[str, list[torch.Tensor]] = {k: [] for k in ("aspect", "error", "offset", "R")}
    for batch in batches:
        z, R, mask = (batch.get(k).double() if batch.get(k).is_floating_point() else batch.get(k)
                      for k in (keys.MEASUREMENT_Z, keys.MEASUREMENT_R, keys.MEASUREMENT_MASK))
        fused_z, fused_R, any_point = fused_measurement(z, R, mask)
        truth = batch.get(keys.TARGET_STATE).double()
        known = any_point & known_truth(batch, 4)
        if keys.MEASUREMENT_SENSOR_POSE not in batch.keys(True):
            raise ValueError(f"aspect_table: the batches need {keys.MEASUREMENT_SENSOR_POSE!r} (the line of sight)")
        pose = batch.get(keys.MEASUREMENT_SENSOR_POSE)[..., 0, :].double()  # a step is one scan of one sensor
        aspect, u, distance, speed = _sight(truth, pose)
        use = known & (speed >= MIN_SPEED) & (distance > 0)
        u = u[use]
        frame = torch.stack([u, torch.stack([-u[:, 1], u[:, 0]], -1)], -2)  # rows: radial, tangential
        columns["aspect"].append(aspect[use])
        columns["error"].append((frame @ (fused_z[..., :2][use] - truth[..., :2][use])[..., None])[..., 0])
        context = {k: pose[use] for k in model.context_keys}
        predicted = model.h(truth[use], context)[..., :2]
        columns["offset"].append((frame @ (predicted - truth[..., :2][use])[..., None])[..., 0])
        columns["R"].append(frame @ fused_R[..., :2, :2][use] @ frame.mT)
    if not columns["aspect"] or sum(len(a) for a in columns["aspect"]) == 0:
        raise ValueError("aspect_table: no step with a point, a known true state and a moving target")
    aspect, error, offset, R = (torch.cat(columns[k]) for k in ("aspect", "error", "offset", "R"))
    bins = []
    for low, high in zip(ASPECT_BINS[:-1], ASPECT_BINS[1:]):
        inside = (aspect >= low) & ((aspect < high) | (high == ASPECT_BINS[-1]))
        count = int(inside.sum())
        row = {"aspect_deg": f"{low}-{high}", "count": count}
        if count:
            e, o, r = error[inside], offset[inside], R[inside]
            left = e - o
            row.update({
                "mean_radial": float(e[:, 0].mean()), "mean_tangential": float(e[:, 1].mean()),
                "std_radial": float(e[:, 0].std(correction=0)), "std_tangential": float(e[:, 1].std(correction=0)),
                "model_offset_radial": float(o[:, 0].mean()), "model_offset_tangential": float(o[:, 1].mean()),
                "left_mean_radial": float(left[:, 0].mean()), "left_std_radial": float(left[:, 0].std(correction=0)),
                "left_std_tangential": float(left[:, 1].std(correction=0)),
                "R_std_radial": math.sqrt(float(r[:, 0, 0].mean())), "R_std_tangential": math.sqrt(float(r[:, 1, 1].mean())),
                "model_R_std_radial": math.sqrt(position_scale * float(r[:, 0, 0].mean())),
                "model_R_std_tangential": math.sqrt(position_scale * float(r[:, 1, 1].mean())),
            })
        bins.append(row)
    return {"model": repr(model), "position_scale": position_scale, "bins": bins}


# ---- The report's tables of both (means over seeds) ----

R_TEST_FIELDS = [("count", "steps"), ("mean_radial", "mean radial (m)"), ("model_offset_radial", "model's offset radial (m)"),
                 ("left_mean_radial", "left radial mean (m)"), ("mean_tangential", "mean tangential (m)"),
                 ("std_radial", "std radial (m)"), ("left_std_radial", "left std radial (m)"),
                 ("std_tangential", "std tangential (m)"), ("R_std_radial", "R std radial (m)"),
                 ("model_R_std_radial", "model R std radial (m)"), ("R_std_tangential", "R std tangential (m)"),
                 ("model_R_std_tangential", "model R std tangential (m)")]


def _seed_mean(values: list, field: str):
    numbers = [v[field] for v in values if v is not None and v.get(field) is not None]
    return sum(numbers) / len(numbers) if numbers else None


def table_nees_by_aspect(by_row: dict[str, list]) -> str:
    """Per row and aspect bin: steps (summed over seeds), mean and median NEES and the share of
    the sum (means over seeds); a last line per row with its overall mean, median and the 5%
    largest values' share."""
    rows = []
    for name, seed_values in by_row.items():
        seeds = [s for s in seed_values if s is not None]
        for i, first in enumerate(seeds[0]["bins"]):
            bins = [s["bins"][i] for s in seeds]
            rows.append([name, first["aspect_deg"], str(sum(b["count"] for b in bins)),
                         *(four_digits(_seed_mean(bins, field)) for field in ("mean", "median", "share"))])
        rows.append([name, "all", "", four_digits(_seed_mean(seeds, "mean")), four_digits(_seed_mean(seeds, "median")),
                     f"largest 5%: {four_digits(_seed_mean(seeds, 'top_5_percent_share'))}"])
    return markdown_table(["estimator", "aspect (deg)", "steps", "mean NEES", "median NEES", "share of the sum"], rows)


def table_r_test(per_seed: list[dict]) -> str:
    """Per aspect bin: each :data:`R_TEST_FIELDS` value, the mean over seeds (steps: their sum)."""
    rows = []
    for i, first in enumerate(per_seed[0]["bins"]):
        values = [seed["bins"][i] for seed in per_seed]
        cells = [str(sum(v["count"] for v in values)) if field == "count" else four_digits(_seed_mean(values, field))
                 for field, _ in R_TEST_FIELDS]
        rows.append([first["aspect_deg"], *cells])
    return markdown_table(["aspect (deg)", *(label for _, label in R_TEST_FIELDS)], rows)

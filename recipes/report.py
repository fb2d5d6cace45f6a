"""The study's report: the paper's tables beside the study's, the rows it lacked, the calibration
control, from metrics.json.

Every number in report.md's tables is printed from the (rounded) values in metrics.json, so the
two always agree (stage times come from timings.json): the mean over seeds with its range
``[min, max]`` (from ``<metric>_per_seed``) where the study ran two or more seeds. Figures show
each drive as one continuous track, as the paper does, on the first seed's world.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from estimators import keys  # noqa: E402
from estimators.equations import fused_measurement  # noqa: E402
from estimators.metrics import PV, EstimationMetrics, chi2_interval, mahalanobis  # noqa: E402
from recipes.r_test import table_nees_by_aspect, table_r_test  # noqa: E402
from recipes.protocol import CALIBRATION, CONTINUOUS, DETECTION_ROWS, HELD_OUT, HELD_OUT_CENTROID  # noqa: E402
from recipes.paper import (NOT_RESOLVED, conclusions_table, four_digits, headline_conclusions,  # noqa: E402
                           markdown_table, paper_comparison, per_seed, with_range)

PAPER_PAIR = ("KalmanNet", "IMM")
COMPONENTS = keys.STATE_NAMES
MEASUREMENT = "Measurement"
SCENE_SPLITS = CONTINUOUS
EXTRA = "KalmanNet (centre targets)"


def step_arrays(out: TensorDictBase) -> dict[str, torch.Tensor]:
    """The per-step values a figure needs, of the real steps of one rolled-out batch (outputs
    beside the batch's measurement, targets and meta)."""
    real = out.get(keys.STEP_MASK)
    fused, _, has_points = fused_measurement(out.get(keys.MEASUREMENT_Z).double(), out.get(keys.MEASUREMENT_R).double(),
                                             out.get(keys.MEASUREMENT_MASK))
    if fused.shape[-1] != keys.MEASUREMENT_DIM:  # raw detections are polar: no Cartesian cluster mean to plot
        has_points = torch.zeros_like(has_points)
    prior = out.get(keys.PRIOR_COVARIANCE).double()[..., PV, PV]
    _, log_prior, ok = mahalanobis(torch.zeros_like(prior[..., 0]), torch.nan_to_num(prior))
    return {
        "time": out.get(("meta", "timestamp"))[real],
        "truth": out.get(keys.TARGET_STATE)[..., :2][real].double(),
        "estimate": out.get(keys.POSTERIOR_STATE)[..., :2][real].double(),
        "cluster_mean": torch.where(has_points[..., None], fused[..., :2], torch.nan)[real],
        "log_volume_prior": torch.where(ok & torch.isfinite(prior).all((-1, -2)), log_prior, torch.nan)[real],
    }


def scene_traces(parts: list[dict[str, torch.Tensor]], metric: EstimationMetrics) -> dict[str, np.ndarray]:
    """One scene's per-step arrays in time order: :func:`step_arrays` of every batch beside the
    metric's traces (kept in the same order)."""
    arrays = {k: torch.cat([p[k] for p in parts]).numpy() for k in parts[0]}
    order = np.argsort(arrays["time"], kind="stable")
    arrays = {k: v[order] for k, v in arrays.items()}
    arrays["time"] = (arrays["time"] - arrays["time"][0]) * 1e-6
    for name, trace in metric.traces().items():
        arrays[name] = trace.numpy()[order]
    return arrays


def _get(results: dict, name: str, split: str, field: str):
    return results.get(name, {}).get(split, {}).get(field)


def _cell(results: dict, name: str, split: str, field: str) -> str:
    """One number of the report: the mean over seeds, with its range [min, max] over them."""
    return with_range(_get(results, name, split, field), per_seed(results, name, split, field))


def _bold_better(results: dict, names: list[str], split: str, field: str, lower_is_better: bool = True) -> list[str]:
    """Each name's cell, the best mean in bold."""
    values = [_get(results, n, split, field) for n in names]
    present = [v for v in values if v is not None]
    best = (min if lower_is_better else max)(present) if present else None
    cells = [_cell(results, n, split, field) for n in names]
    return [f"**{c}**" if v is not None and v == best and len(present) > 1 else c for c, v in zip(cells, values)]


def unanimous(verdicts: list[str]) -> str:
    """One verdict for all seeds: theirs where they agree, else "not resolved"."""
    return verdicts[0] if len(set(verdicts)) == 1 else NOT_RESOLVED


HELD_OUT_FIELDS = [("position_rmse", "RMSE pos (m)"), ("mae_x", "MAE x (m)"), ("mae_y", "MAE y (m)"),
                   ("sigma_x", "σ x (m)"), ("sigma_y", "σ y (m)")]
ALL_FIELDS = [("position_rmse", "RMSE pos"), ("velocity_rmse", "RMSE vel"), ("acceleration_rmse", "RMSE acc"),
              ("nees_mean", "NEES"), ("nees_inside_95", "NEES in 95%"), ("nis_mean", "NIS"), ("nis_dof_mean", "NIS dof"),
              ("nis_inside_95", "NIS in 95%"), ("covariance_volume_geomean", "cov. volume")]
CONSISTENCY_FIELDS = [("nees_mean", "NEES"), ("nees_inside_95", "NEES in 95%"), ("nis_mean", "NIS"),
                      ("nis_dof_mean", "NIS dof"), ("nis_inside_95", "NIS in 95%"),
                      ("innovation_autocorrelation_lag1", "innovation autocorr. lag 1"),
                      ("innovation_autocorrelation_mean", "mean lags 1-10")]
CALIBRATION_FIELDS = [(CALIBRATION, "nees_mean", "NEES, z = truth + noise from R"),
                      (CALIBRATION, "nees_inside_95", "in 95%"),
                      (CALIBRATION, "nis_mean", "NIS (cal.)"), (CALIBRATION, "nis_dof_mean", "NIS dof"),
                      (HELD_OUT, "nees_mean", "NEES, real z"),
                      (HELD_OUT, "nees_position_mean", "of it: position (2 dof)"),
                      (HELD_OUT, "nees_velocity_mean", "velocity (2 dof)")]


def table_held_out(results: dict) -> str:
    names = [n for n in results if HELD_OUT_CENTROID in results[n]]
    rows = [[name, *(_cell(results, name, HELD_OUT_CENTROID, f) for f, _ in HELD_OUT_FIELDS)] for name in names]
    return markdown_table(["estimator", *(label for _, label in HELD_OUT_FIELDS)], rows)


def table_scene(results: dict, split: str, names: tuple[str, ...] = PAPER_PAIR) -> str:
    names = [n for n in names if split in results.get(n, {})]
    fields = [(f"{q}_rmse", f"RMSE {q}") for q in ("position", "velocity", "acceleration")]
    fields += [(f"mae_{c}", f"MAE {c}") for c in COMPONENTS] + [(f"sigma_{c}", f"σ {c}") for c in COMPONENTS]
    rows = [[label, *_bold_better(results, names, split, f)] for f, label in fields]
    return markdown_table(["metric", *names], rows)


def table_all(results: dict, splits: list[str]) -> str:
    rows = [[split, name, *(_cell(results, name, split, f) for f, _ in ALL_FIELDS)]
            for split in splits for name in results if split in results[name]]
    return markdown_table(["split", "estimator", *(label for _, label in ALL_FIELDS)], rows)


def measurement_ratios(results: dict, splits: list[str]) -> list[dict]:
    """Each filter's position RMSE over the measurement row's, per split (< 1: it helps):
    ``ratios`` on each seed (its own world's two numbers), ``ratio`` their mean."""
    rows = []
    for split in splits:
        baseline = _get(results, MEASUREMENT, split, "position_rmse")
        for name in results:
            value = _get(results, name, split, "position_rmse")
            if name == MEASUREMENT or baseline is None or value is None:
                continue
            values, baselines = (per_seed(results, n, split, "position_rmse") for n in (name, MEASUREMENT))
            if len(values) == len(baselines) > 0 and None not in values and None not in baselines:
                ratios = [v / b for v, b in zip(values, baselines)]
            else:  # results without per-seed values: one seed
                ratios = [value / baseline]
            rows.append({"split": split, "estimator": name, "ratio": sum(ratios) / len(ratios), "ratios": ratios})
    return rows


def table_measurement(results: dict, splits: list[str]) -> str:
    def verdict(ratio: float) -> str:
        return "yes" if ratio <= 1.0 else "within 2%" if ratio <= 1.02 else "no"

    def ratio(r: dict) -> str:
        low, high = min(r["ratios"]), max(r["ratios"])
        return f"{r['ratio']:.3f}" + (f" [{low:.3f}, {high:.3f}]" if len(r["ratios"]) > 1 else "")

    rows = [[r["split"], r["estimator"], _cell(results, r["estimator"], r["split"], "position_rmse"),
             _cell(results, MEASUREMENT, r["split"], "position_rmse"), ratio(r), unanimous([verdict(x) for x in r["ratios"]])]
            for r in measurement_ratios(results, splits)]
    return markdown_table(["split", "estimator", "RMSE pos", "measurement's", "ratio", "beats it (every seed)"], rows)


def table_calibration(results: dict) -> str:
    names = [n for n in results if CALIBRATION in results[n]]
    rows = [[name, *(_cell(results, name, split, f) for split, f, _ in CALIBRATION_FIELDS)] for name in names]
    return markdown_table(["estimator", *(label for _, _, label in CALIBRATION_FIELDS)], rows)


def table_consistency(results: dict, splits: list[str]) -> str:
    """NEES and NIS of every estimator on ``splits`` (the drives): split | estimator | ..."""
    rows = [[split, name, *(_cell(results, name, split, f) for f, _ in CONSISTENCY_FIELDS)]
            for split in splits for name in results if split in results[name]]
    return markdown_table(["split", "estimator", *(label for _, label in CONSISTENCY_FIELDS)], rows)


def table_bias(results: dict, splits: list[str]) -> str:
    fields = [("nees_position_mean", "position NEES (2 dof)"), ("mean_error_x", "mean error x (m)"),
              ("mean_error_y", "mean error y (m)"), ("sigma_x", "σ x (m)"), ("sigma_y", "σ y (m)")]
    rows = [[split, *(_cell(results, MEASUREMENT, split, f) for f, _ in fields)]
            for split in splits if split in results.get(MEASUREMENT, {})]
    return markdown_table(["split", *(label for _, label in fields)], rows)


def table_training(trained: dict) -> str:
    """A row per trained estimator and seed: when it stopped and which epoch it kept."""
    fields = [("epochs_run", "epochs run"), ("best_epoch", "best epoch (from 0)"),
              ("best_validation_loss", "best validation loss"), ("steps", "optimiser steps"),
              ("skipped_steps", "skipped steps")]
    rows = []
    for name, info in trained.items():
        for run in info.get("seeds", [info]):
            after = run["best_epoch"] + 1 > run["epochs_run"] / 3
            rows.append([name, str(run.get("data_seed", "–")), str(run.get("init_seed", "–")), str(info["targets"]),
                         *(four_digits(v) if isinstance(v := run.get(f), float) else str(v) for f, _ in fields),
                         "yes" if after else "no", str(info["max_epochs"]), str(info["patience"])])
    header = ["estimator", "data seed", "init seed", "targets", *(label for _, label in fields),
              "best after the first third", "max epochs", "patience"]
    return markdown_table(header, rows)


def table_fitted(config: dict, seeds: list) -> str:
    """A row per fitted estimator and seed: its R position scale (fitted on the training split)
    and its turn rate (candidates from the training split, chosen on the validation split)."""
    scales, turns = config.get("position_noise_scale_per_seed", {}), config.get("turn_rate_per_seed", {})
    rows = []
    for name in dict.fromkeys([*scales, *turns]):
        for i, seed in enumerate(seeds):
            scale = (scales.get(name) or [None] * len(seeds))[i]
            turn = (turns.get(name) or [None] * len(seeds))[i] or {}
            candidates = ", ".join(f"{c:g} ({four_digits(r)} m)" for c, r in zip(turn.get("candidates", []),
                                                                         turn.get("validation_position_rmse", [])))
            rows.append([name, str(seed), four_digits(scale) if scale is not None else "–", candidates or "–",
                         four_digits(turn["chosen"]) if "chosen" in turn else "–"])
    return markdown_table(["estimator", "data seed", "R position scale (train)",
                           "turn-rate candidates, rad/s (validation position RMSE)", "turn rate chosen, rad/s"], rows)


def table_data(data: dict) -> str:
    """Per split: its windows and the fraction of its clusters they keep, over seeds."""
    windows, kept = data.get("windows", {}), data.get("clusters_kept", {})
    rows = [[split, with_range(windows.get(split), data.get("windows_per_seed", {}).get(split, [])),
             with_range(kept.get(split), data.get("clusters_kept_per_seed", {}).get(split, [])),
             ", ".join(data.get("sequences", {}).get(split, []))] for split in windows]
    return markdown_table(["split", "windows", "clusters kept", "sequences (first seed)"], rows)


def table_stages(stage_seconds: dict[str, float], per_seed_seconds: dict[str, list[float]] | None) -> str:
    """Each stage's time in all and per seed (mean [min, max])."""
    rows = []
    for stage, seconds in stage_seconds.items():
        each = (per_seed_seconds or {}).get(stage, [])
        mean = sum(each) / len(each) if each else None
        rows.append([stage, f"{seconds:.1f}", f"{mean:.1f} [{min(each):.1f}, {max(each):.1f}]" if len(each) > 1
                     else f"{seconds:.1f}"])
    return markdown_table(["stage", "seconds, all seeds", "per seed"], rows)


# The study's split for each of the paper's: Table I (the paper's held-out "validation") is the
# study's held-out test split on centroid targets, the drives continuous.
PAPER_SPLITS = {"validation": HELD_OUT_CENTROID, **SCENE_SPLITS}


def _scene_figures(figures: Path, scene: str, traces: dict[str, dict]) -> list[str]:
    lo, hi = chi2_interval(4)
    pair = [n for n in PAPER_PAIR if n in traces]
    written = []

    def save(fig, name):
        path = figures / f"{scene}_{name}.png"
        fig.tight_layout()
        tmp = path.with_suffix(f".tmp-{os.getpid()}.png")
        fig.savefig(tmp, dpi=110)
        plt.close(fig)
        os.replace(tmp, path)
        written.append(path.name)

    first = traces[pair[0]]
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(*first["cluster_mean"].T, ".", ms=2, color="0.6", label="fused measurement (input)")
    ax.plot(*first["truth"].T, "-", color="k", lw=1.5, label="ground truth")
    for name in pair:
        ax.plot(*traces[name]["estimate"].T, "-", lw=1, label=name)
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{scene}: trajectory (one continuous track)")
    ax.axis("equal")
    ax.legend(fontsize=8)
    save(fig, "trajectory")

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for name in pair:
        t = traces[name]["time"]
        top.plot(t, np.sqrt(traces[name]["position_squared_error"]), lw=1, label=name)
        bottom.plot(t, np.sqrt(traces[name]["velocity_squared_error"]), lw=1, label=name)
    top.set(ylabel="position error (m)", title=f"{scene}: error over time")
    bottom.set(ylabel="velocity error (m/s)", xlabel="time (s)")
    top.legend(fontsize=8)
    save(fig, "rmse")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    if "IMM" in traces:
        ax.semilogy(traces["IMM"]["time"], np.exp(traces["IMM"]["log_volume_prior"]), lw=1, label="IMM predicted")
        ax.semilogy(traces["IMM"]["time"], np.exp(traces["IMM"]["log_covariance_volume"]), lw=1, label="IMM updated")
    if "KalmanNet" in traces:
        ax.semilogy(traces["KalmanNet"]["time"], np.exp(traces["KalmanNet"]["log_covariance_volume"]), lw=1, label="KalmanNet updated")
    ax.set(xlabel="time (s)", ylabel="sqrt det P (pos+vel)", title=f"{scene}: covariance volume")
    ax.legend(fontsize=8)
    save(fig, "covariance_volume")

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for name in pair:
        top.semilogy(traces[name]["time"], traces[name]["nees"], lw=0.8, label=name)
        bottom.semilogy(traces[name]["time"], traces[name]["nis"], lw=0.8, label=name)
    for ax, label in ((top, "NEES"), (bottom, "NIS per step")):
        ax.axhline(lo, ls=":", color="k", lw=1)
        ax.axhline(hi, ls=":", color="k", lw=1)
        ax.set(ylabel=label)
    top.set(title=f"{scene}: consistency (dotted: 95% χ² interval, 4 dof; NIS has 2 + velocity rank)")
    bottom.set(xlabel="time (s)")
    top.legend(fontsize=8)
    save(fig, "nees_nis")
    return written


def _protocol(metrics: dict) -> list[str]:
    parameters = metrics["data"].get("parameters", {})
    return [
        "Protocol of Mehrfard et al. (2024): K-step windows of a vehicle's radar clusters, up to four points per step",
        "(the cluster's points, or those of minimum, median and maximum Doppler, and their mean) as sequential updates.",
        f"Measurement model (`point_covariance = {parameters.get('point_covariance', '?')}`): the b points of a step",
        "together carry the information of one fused measurement (each gets b·R_fused, so the b updates equal one",
        "update with the mean point); R_fused holds the sensor noise of the mean, the offset of a detection on the",
        f"contour of a {parameters.get('extent', '?')} m object (common to the step's points; its correlation in time",
        "is not modelled), the Doppler fit's covariance and a rotation term of "
        f"{parameters.get('yaw_rate_std', '?')} rad/s across the line of sight.",
        "σ is the standard deviation of the signed error. NEES is on position+velocity (4 dof); NIS is per step after",
        "its updates, the points fused, with 2 + velocity rank degrees of freedom (a single detection's Doppler",
        "informs the radial velocity only). The oracle is a Kalman filter told the true acceleration, with the same",
        "measurements and R: its NEES measures R, not the difficulty of the motion. KalmanNet is trained against",
        "centroid targets (what real data allow); the tuned IMM, tuning only its noise and transition matrix, against",
        "the true centre (against centroids, which the measurement all but equals, its noise grows without bound).",
    ]


def write_report(out: Path, metrics: dict, traces: dict[str, dict], stage_seconds: dict[str, float] | None = None,
                 per_seed_seconds: dict[str, list[float]] | None = None) -> None:
    """``out/report.md``, ``out/metrics.json`` and ``out/figures/*.png``, each written atomically
    (the figures from ``traces``, the first seed's)."""
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    results = metrics["results"]
    present = lambda split: any(split in r for r in results.values())  # noqa: E731
    splits = [s for s in (HELD_OUT, *SCENE_SPLITS.values(), *SCENE_SPLITS) if present(s)]
    images = {}
    for scene, split in SCENE_SPLITS.items():
        scene_traces_ = {name: t[split] for name, t in traces.items() if split in t}
        if any(n in scene_traces_ for n in PAPER_PAIR):
            images[scene] = _scene_figures(figures, scene, scene_traces_)
    data = metrics["data"]
    seeds = metrics.get("seeds", [metrics["seed"]])
    source = ("synthetic: simulated by kalmanbench in the RadarScenes layout, with exact ground truth"
              if data["synthetic"] else f"RadarScenes at {data['source']}")
    lines = [
        "# kalmanbench study: KalmanNet against classical filters on radar clusters",
        "",
        f"Data: {source}. Preset `{metrics['preset']}`; seeds {seeds} (data seeds: each its own "
        f"{'simulated world' if data['synthetic'] else 'run on the same data'}; initialisation and training seeds "
        f"{metrics.get('init_seeds', [])}). Every number is the mean over the seeds"
        + (", with its range [min, max] over them." if len(seeds) > 1 else "."),
        "",
        "Splits, by sequence: `train` (trained on), `validation` (early stopping: every choice the study makes) and "
        "`test`, held out (nothing trains or selects on it): the held-out numbers below are the test split's and the "
        "two drives'."
        + (" This source has no test sequences of its own: every other validation sequence in natural name order (the "
           "2nd, 4th, ...) was converted into `test`, the others stay `validation`."
           if data.get("parameters", {}).get("test_from_validation") else "")
        + " The test split and the drives keep their short tracks and tails (a last window shorter than K is padded; "
        "padded steps count in no metric); train and validation are whole K-step windows.",
        "",
        table_data(data),
        "",
        *_protocol(metrics),
        "",
        "## Against the paper: its Tables I-III beside the study's numbers",
        "",
        "Table I is the held-out test split against centroid targets (KalmanNet trained against centroids, as real",
        "RadarScenes allows); Tables II and III are the drives as one continuous track each, as the paper shows them.",
        "",
        paper_comparison(results, PAPER_SPLITS),
        "",
        "## The paper's headline conclusions: does the study agree?",
        "",
        "Judged on every seed: the study agrees (or disagrees) only where every seed does; where the seeds differ "
        "(the range straddles the claim) it is not resolved.",
        "",
        conclusions_table(headline_conclusions(results, PAPER_SPLITS)),
        "",
        f"## Table I: held-out test windows against centroid targets (`{HELD_OUT_CENTROID}`)",
        "",
        table_held_out(results),
        "",
    ]
    for number, (scene, split) in zip(("II", "III"), SCENE_SPLITS.items()):
        if present(split):
            lines += [f"## Table {number}: `{split}` (better of KalmanNet and IMM in bold)", "", table_scene(results, split), ""]
    lines += ["## Every estimator: accuracy and consistency", "",
              "`test` is the held-out windows against the true centre; `*_continuous` the drives as one track; "
              "`eight`/`follow` the same drives in K-step windows that restart the filters.", "",
              table_all(results, splits), ""]
    if MEASUREMENT in results:
        lines += ["## Does every filter beat the measurement it is fed?", "",
                  "Position RMSE against the measurement row's (the step's fused measurement itself); a ratio below 1 means "
                  "the filter helps. No filter without a model of the contour offset can remove that bias.", "",
                  table_measurement(results, splits), ""]
    if present(CALIBRATION):
        lines += ["## Calibration control: the same windows, z = truth + noise drawn from the written R", "",
                  "A filter whose models are right is consistent here (NEES near 4). The excess on the real measurements "
                  "is then what R does not describe, split into its position and velocity parts (2 dof each).", "",
                  table_calibration(results), ""]
    drives = [s for s in SCENE_SPLITS.values() if present(s)]
    if drives or present(HELD_OUT):
        lines += ["## Consistency on the test split and the drives: NEES, NIS and innovation whiteness", "",
                  "NEES on position+velocity (4 dof; its 95% interval is that of 4 dof), NIS per step with its mean degrees "
                  "of freedom (2 + velocity rank) beside it; no per-update NIS, since a step's points share one contour "
                  "offset and are not independent. Whiteness: the time-average autocorrelation of each step's whitened "
                  "innovation (the fused one; a raw-detection filter's first update of the step) at lag 1 and its mean over "
                  "lags 1-10 steps, near 0 (within a few hundredths here) for white innovations; a bias that persists over "
                  "steps makes it positive.", "",
                  table_consistency(results, [s for s in (HELD_OUT, *drives) if present(s)]), ""]
    if MEASUREMENT in results:
        lines += ["## What R does not describe: the measurement's own error", "",
                  "The measurement row's position NEES would be 2 if R described its error; its mean error is the part of the "
                  "contour offset that does not average out (the offset is also correlated in time, which no white R can say).",
                  "", table_bias(results, splits), ""]
    detection_rows = [n for n in DETECTION_ROWS if n in results]
    if detection_rows:
        lines += ["## Without the pre-fit: the filters on the raw radar detections", "",
                  "The same windows and the same b-point selection, but each selected raw detection (range, azimuth, "
                  "compensated Doppler in its sensor's frame, with the sensor's pose) is an extended-Kalman update (the "
                  "visible-face row's: an unscented one, of the detection seen at the car's expected visible point), instead "
                  "of the converter's Cartesian points and Doppler velocity fit. R holds the sensor's noise, the contour "
                  "offset (shared by the step's points, so each carries b times its share) and the cluster's Doppler "
                  "spread. A single detection informs the radial velocity only; NIS is per update (3 dof) summed over "
                  "the step's updates. In the calibration control their per-update NIS is near 3 (R describes the synthetic "
                  "detections) but their NEES is above 4: without a measured Cartesian velocity the estimate leans on the "
                  "motion model, which does not describe the simulated vehicles' manoeuvres (a larger process noise brings "
                  "it towards 4), and the linearisation of a polar measurement whose contour-offset noise is large adds to it: "
                  "a car a few metres away spans tens of degrees of azimuth, and a window that starts there can lose the "
                  "track (its NEES then dominates the mean; the median stays near that of the Cartesian filters).", "",
                  table_all({n: results[n] for n in ("IMM", "CA Kalman filter", *detection_rows) if n in results}, splits), ""]
    if EXTRA in results:
        lines += ["## Extra experiment: KalmanNet trained against the true centre", "",
                  "Simulated data know the object's centre; real RadarScenes does not. Trained against it, KalmanNet can learn "
                  "the contour offset that the reproduction's centroid targets contain.", "",
                  table_all({n: results[n] for n in ("KalmanNet", EXTRA) if n in results}, splits), ""]
    if metrics.get("r_test_per_seed"):
        lines += ["## The R test: the measurement's position error per aspect, beside the models", "",
                  "The held-out test split, every step of a moving target: the fused point's error in the line-of-sight frame "
                  "(radial: away from the sensor; tangential across it), binned by aspect (the angle between the line of "
                  "sight and the heading: 0° the sensor sees the rear, 90° the side, 180° the front). Beside it the offset "
                  "the visible-face model predicts, what it leaves (left), and the standard deviations the converter's R "
                  "gives and the visible-face row's scaled R. A white R is right where the mean is 0 and the standard "
                  "deviations match. Means over the seeds.", "", table_r_test(metrics["r_test_per_seed"]), ""]
    if metrics.get("nees_by_aspect_per_seed"):
        lines += ["## Where the visible-face rows' NEES comes from", "",
                  "The held-out test split, every real step of a moving target, in the R test's aspect bins: the mean and "
                  "median NEES (4 dof) and the bin's share of the NEES summed over all steps; below, the share the 5% "
                  "largest values carry. Means over the seeds (steps: their sum).", "",
                  table_nees_by_aspect(metrics["nees_by_aspect_per_seed"]), ""]
    if metrics["config"].get("position_noise_scale_per_seed") or metrics["config"].get("turn_rate_per_seed"):
        lines += ["## Fitted on the training split, chosen on the validation split", "",
                  "The visible-face row's R position scale is fitted on the training split against the true centre; its two "
                  "turn modes take the quantile (75, 90, 95, 99%) of the training split's true yaw rates with the lowest "
                  "position RMSE on the validation split. No number of the test split or the drives enters either.", "",
                  table_fitted(metrics["config"], seeds), ""]
    if metrics["config"].get("trained"):
        lines += ["## Training (early stopping on the validation loss; the best epoch's weights kept)", "",
                  "Per trained row and seed; converged where the best epoch is not in the first third of the epochs run.",
                  "", table_training(metrics["config"]["trained"]), ""]
    if stage_seconds:
        lines += ["## Time of each stage", "", table_stages(stage_seconds, per_seed_seconds), ""]
    for scene, names in images.items():
        lines += [f"## Figures: `{scene}` (seed {seeds[0] if seeds else metrics['seed']})", ""] + [f"![{n}](figures/{n})" for n in names] + [""]
    lines += [f"Generated {metrics['created']} with torch {metrics['versions']['torch']}; "
              f"data manifest sha256 {data['manifest_sha256'][:16]}…; the same numbers, and the configuration, in metrics.json.", ""]
    write_atomically(out / "report.md", "\n".join(lines))
    write_atomically(out / "metrics.json", json.dumps(metrics, indent=1, sort_keys=True))


def write_atomically(path: Path, text: str) -> None:
    """Write under a temporary name, then rename: a file that exists is complete."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)

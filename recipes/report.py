"""The study's report: the paper's tables and figures, the rows it lacked, from metrics.json.

Every number in report.md is printed from the (rounded) values in metrics.json, so the two
always agree. Figures show one scene over time, the windows of K steps laid end to end (each
window restarts its filter, as in the paper's protocol).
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

from estimators import keys, rollout  # noqa: E402
from estimators.metrics import PV, EstimationMetrics, chi2_interval, mahalanobis  # noqa: E402

PAPER_PAIR = ("KalmanNet", "IMM")
COMPONENTS = keys.STATE_NAMES


@torch.no_grad()
def scene_traces(estimator, datamodule, split: str) -> dict[str, np.ndarray]:
    """Per-step arrays of one scene (in time order) for the figures."""
    if datamodule.manifest is None:
        datamodule.setup("test")
    loader = datamodule._loader(split, train=False)
    parts = {k: [] for k in ("time", "truth", "estimate", "cluster_mean", "log_volume_prior")}
    metric = EstimationMetrics(keep_traces=True)
    for batch in loader:
        out = rollout(estimator, batch).update(batch.select("target", keys.STEP_MASK, strict=False))
        metric.update(out)
        real = batch.get(keys.STEP_MASK)
        mask = batch.get(keys.MEASUREMENT_MASK)
        points = batch.get(keys.MEASUREMENT_Z)[..., :2]
        mean = (points * mask[..., None]).sum(-2) / mask.sum(-1, keepdim=True).clamp_min(1)
        mean = torch.where(mask.any(-1, keepdim=True), mean, torch.nan)
        prior = out.get(keys.PRIOR_COVARIANCE).double()[..., PV, PV]
        _, log_prior, ok = mahalanobis(torch.zeros_like(prior[..., 0]), torch.nan_to_num(prior))
        parts["time"].append(batch.get(("meta", "timestamp"))[real])
        parts["truth"].append(batch.get(keys.TARGET_STATE)[..., :2][real])
        parts["estimate"].append(out.get(keys.POSTERIOR_STATE)[..., :2][real])
        parts["cluster_mean"].append(mean[real])
        parts["log_volume_prior"].append(torch.where(ok, log_prior, torch.nan)[real])
    arrays = {k: torch.cat(v).double().numpy() if k != "time" else torch.cat(v).numpy() for k, v in parts.items()}
    order = np.argsort(arrays["time"], kind="stable")
    arrays = {k: v[order] for k, v in arrays.items()}
    arrays["time"] = (arrays["time"] - arrays["time"][0]) * 1e-6
    for name, trace in metric.traces().items():
        arrays[name] = trace.numpy()[order]
    return arrays


def _fmt(value) -> str:
    return "–" if value is None else f"{value:.4g}"


def _bold_better(values: list, lower_is_better: bool = True) -> list[str]:
    present = [v for v in values if v is not None]
    best = (min if lower_is_better else max)(present) if present else None
    return [f"**{_fmt(v)}**" if v is not None and v == best and len(present) > 1 else _fmt(v) for v in values]


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def table_held_out(results: dict) -> str:
    names = [n for n in results if "validation" in results[n]]
    names = [n for n in ("KalmanNet",) if n in names] + [n for n in names if n != "KalmanNet"]
    fields = [("position_rmse", "RMSE pos (m)"), ("mae_x", "MAE x (m)"), ("mae_y", "MAE y (m)"),
              ("sigma_x", "σ x (m)"), ("sigma_y", "σ y (m)")]
    rows = [[name, *(_fmt(results[name]["validation"].get(f)) for f, _ in fields)] for name in names]
    return _table(["estimator", *(label for _, label in fields)], rows)


def table_scene(results: dict, scene: str, names: tuple[str, ...] = PAPER_PAIR) -> str:
    names = [n for n in names if scene in results.get(n, {})]
    fields = [(f"{q}_rmse", f"RMSE {q}") for q in ("position", "velocity", "acceleration")]
    fields += [(f"mae_{c}", f"MAE {c}") for c in COMPONENTS] + [(f"sigma_{c}", f"σ {c}") for c in COMPONENTS]
    rows = [[label, *_bold_better([results[n][scene].get(f) for n in names])] for f, label in fields]
    return _table(["metric", *names], rows)


def table_all(results: dict, splits: list[str]) -> str:
    fields = [("position_rmse", "RMSE pos"), ("velocity_rmse", "RMSE vel"), ("acceleration_rmse", "RMSE acc"),
              ("nees_mean", "NEES"), ("nees_inside_95", "NEES in 95%"), ("nis_mean", "NIS"),
              ("nis_inside_95", "NIS in 95%"), ("covariance_volume_geomean", "cov. volume")]
    rows = [[split, name, *(_fmt(results[name][split].get(f)) for f, _ in fields)]
            for split in splits for name in results if split in results[name]]
    return _table(["split", "estimator", *(label for _, label in fields)], rows)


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
    ax.plot(*first["cluster_mean"].T, ".", ms=2, color="0.6", label="cluster mean (input)")
    ax.plot(*first["truth"].T, "-", color="k", lw=1.5, label="ground truth")
    for name in pair:
        ax.plot(*traces[name]["estimate"].T, "-", lw=1, label=name)
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{scene}: trajectory")
    ax.axis("equal")
    ax.legend(fontsize=8)
    save(fig, "trajectory")

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for name in pair:
        t = traces[name]["time"]
        top.plot(t, np.sqrt(traces[name]["position_squared_error"]), lw=1, label=name)
        bottom.plot(t, np.sqrt(traces[name]["velocity_squared_error"]), lw=1, label=name)
    top.set(ylabel="position error (m)", title=f"{scene}: RMSE over time")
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
    for ax, label in ((top, "NEES"), (bottom, "NIS")):
        ax.axhline(lo, ls=":", color="k", lw=1)
        ax.axhline(hi, ls=":", color="k", lw=1)
        ax.set(ylabel=label)
    top.set(title=f"{scene}: consistency (dotted: 95% χ² interval, 4 dof)")
    bottom.set(xlabel="time (s)")
    top.legend(fontsize=8)
    save(fig, "nees_nis")
    return written


def write_report(out: Path, metrics: dict, traces: dict[str, dict]) -> None:
    """``out/report.md``, ``out/metrics.json`` and ``out/figures/*.png``, each written atomically."""
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    results = metrics["results"]
    splits = [s for s in ("validation", "eight", "follow") if any(s in r for r in results.values())]
    images = {}
    for scene in ("eight", "follow"):
        scene_traces_ = {name: t[scene] for name, t in traces.items() if scene in t}
        if scene_traces_:
            images[scene] = _scene_figures(figures, scene, scene_traces_)
    data = metrics["data"]
    source = ("synthetic: simulated by kalmanbench in the RadarScenes layout, with exact ground truth"
              if data["synthetic"] else f"RadarScenes at {data['source']}")
    lines = [
        "# kalmanbench study: KalmanNet against classical filters on radar clusters",
        "",
        f"Data: {source}; windows {data['windows']}. Preset `{metrics['preset']}`, seed {metrics['seed']}.",
        "Protocol of Mehrfard et al. (2024): K-step windows of a vehicle's radar clusters, up to four points",
        "per step as sequential updates; metrics on position+velocity (NEES, NIS against the 95% χ² interval",
        "of 4 dof). The CA Kalman filter, the tuned IMM and the oracle are the rows the paper lacked. The",
        "oracle is a Kalman filter told the true acceleration (the manoeuvre) with the same measurements and R:",
        "the floor for a model-based filter. It is no floor for a learned one, which can also learn what R",
        "does not describe (detections lie on the contour, the target is the object's centre).",
        "",
        "## Table I: held-out split of the training distribution",
        "",
        table_held_out(results),
        "",
    ]
    for number, scene in (("II", "eight"), ("III", "follow")):
        if scene in splits:
            lines += [f"## Table {number}: `{scene}` (better of KalmanNet and IMM in bold)", "", table_scene(results, scene), ""]
    lines += ["## Every estimator: accuracy and consistency", "", table_all(results, splits), ""]
    for scene, names in images.items():
        lines += [f"## Figures: `{scene}`", ""] + [f"![{n}](figures/{n})" for n in names] + [""]
    lines += [f"Generated {metrics['created']} with torch {metrics['versions']['torch']}; "
              f"data manifest sha256 {data['manifest_sha256'][:16]}…; the same numbers, and the configuration, in metrics.json.", ""]
    for name, text in (("report.md", "\n".join(lines)), ("metrics.json", json.dumps(metrics, indent=1, sort_keys=True))):
        tmp = out / f".{name}.tmp-{os.getpid()}"
        tmp.write_text(text)
        os.replace(tmp, out / name)

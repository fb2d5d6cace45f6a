"""The smoke study end to end: tables, figures, numbers that match metrics.json, physics, determinism."""

import json
import re

import pytest

from recipes.report import COMPONENTS, _fmt
from recipes.study import run_study


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    first = tmp_path_factory.mktemp("study_a")
    second = tmp_path_factory.mktemp("study_b")
    run_study("smoke", first, seed=0, progress=False)
    run_study("smoke", second, seed=0, progress=False)
    return first, second


def _tables(report: str) -> dict[str, list[list[str]]]:
    """Markdown tables by the heading above them, rows as cell lists (bold stripped)."""
    tables, heading, rows = {}, None, []
    for line in report.splitlines() + [""]:
        if line.startswith("## "):
            heading = line[3:]
        elif line.startswith("|"):
            if not line.startswith("|---"):
                rows.append([c.strip().strip("*") for c in line.strip("|").split("|")])
        elif rows:
            tables[heading] = rows
            rows = []
    return tables


def test_report_has_the_three_tables_and_the_figures(two_runs):
    out, _ = two_runs
    report = (out / "report.md").read_text()
    tables = _tables(report)
    assert any(h.startswith("Table I:") for h in tables)
    assert any(h.startswith("Table II:") and "eight" in h for h in tables)
    assert any(h.startswith("Table III:") and "follow" in h for h in tables)
    for scene in ("eight", "follow"):
        for figure in ("trajectory", "rmse", "covariance_volume", "nees_nis"):
            path = out / "figures" / f"{scene}_{figure}.png"
            assert path.stat().st_size > 5000
            assert f"figures/{path.name}" in report


def test_every_number_in_the_report_is_the_one_in_metrics_json(two_runs):
    out, _ = two_runs
    results = json.loads((out / "metrics.json").read_text())["results"]
    tables = _tables((out / "report.md").read_text())
    checked = 0
    for heading, rows in tables.items():
        header, body = rows[0], rows[1:]
        if heading.startswith("Every estimator"):
            fields = ["position_rmse", "velocity_rmse", "acceleration_rmse", "nees_mean", "nees_inside_95",
                      "nis_mean", "nis_inside_95", "covariance_volume_geomean"]
            for split, name, *values in body:
                for field, value in zip(fields, values):
                    assert value == _fmt(results[name][split].get(field)), (split, name, field)
                    checked += 1
        elif heading.startswith("Table I:"):
            for name, *values in body:
                for field, value in zip(["position_rmse", "mae_x", "mae_y", "sigma_x", "sigma_y"], values):
                    assert value == _fmt(results[name]["validation"].get(field))
                    checked += 1
        elif heading.startswith("Table II") or heading.startswith("Table III"):
            scene = re.search(r"`(\w+)`", heading).group(1)
            fields = [f"{q}_rmse" for q in ("position", "velocity", "acceleration")]
            fields += [f"mae_{c}" for c in COMPONENTS] + [f"sigma_{c}" for c in COMPONENTS]
            for field, (_, *values) in zip(fields, body):
                for name, value in zip(header[1:], values):
                    assert value == _fmt(results[name][scene].get(field)), (scene, name, field)
                    checked += 1
    assert checked > 100


def test_on_eight_the_physics_orders_the_filters(two_runs):
    out, _ = two_runs
    eight = {name: r["eight"] for name, r in json.loads((out / "metrics.json").read_text())["results"].items()}
    assert eight["IMM"]["velocity_rmse"] < eight["CA Kalman filter"]["velocity_rmse"]
    assert eight["Oracle"]["velocity_rmse"] < min(eight["IMM"]["velocity_rmse"], eight["CA Kalman filter"]["velocity_rmse"])


def test_same_seed_same_metrics(two_runs):
    first, second = (json.loads((out / "metrics.json").read_text()) for out in two_runs)
    for run in (first, second):
        run.pop("created")
    assert first == second
    assert first["data"]["manifest_sha256"] and first["versions"]["torch"] and first["seed"] == 0

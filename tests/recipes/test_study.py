"""The smoke study end to end: tables, figures, numbers that match metrics.json, physics, determinism."""

import json
import re

import pytest

from recipes.report import ALL_FIELDS, COMPONENTS, HELD_OUT_FIELDS, _fmt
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
    assert any(h.startswith("Table I:") and "validation_centroid" in h for h in tables)
    assert any(h.startswith("Table II:") and "eight_continuous" in h for h in tables)
    assert any(h.startswith("Table III:") and "follow_continuous" in h for h in tables)
    assert any(h.startswith("Calibration control") for h in tables)
    # The paper's numbers beside the study's, and its conclusions checked one by one.
    results = json.loads((out / "metrics.json").read_text())["results"]
    section = report[report.index("### Table II"):report.index("### Table III")]
    row = next(line for line in section.splitlines() if line.startswith("| RMSE position (m)"))
    study = {name: _fmt(results[name]["eight_continuous"]["position_rmse"]) for name in ("KalmanNet", "IMM")}
    assert row == f"| RMSE position (m) | 1.23 | {study['KalmanNet']} | 1.08 | {study['IMM']} |"
    conclusions = next(rows for h, rows in tables.items() if h.startswith("The paper's headline conclusions"))
    assert conclusions[0] == ["claim", "paper", "study", "agrees"] and len(conclusions) == 10
    assert {row[-1] for row in conclusions[1:]} <= {"yes", "no", "–"}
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
            fields = [f for f, _ in ALL_FIELDS]
            for split, name, *values in body:
                for field, value in zip(fields, values):
                    assert value == _fmt(results[name][split].get(field)), (split, name, field)
                    checked += 1
        elif heading.startswith("Table I:"):
            for name, *values in body:
                for field, value in zip([f for f, _ in HELD_OUT_FIELDS], values):
                    assert value == _fmt(results[name]["validation_centroid"].get(field))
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
    eight = {name: r["eight_continuous"] for name, r in json.loads((out / "metrics.json").read_text())["results"].items()}
    assert eight["IMM"]["velocity_rmse"] < eight["CA Kalman filter"]["velocity_rmse"]
    assert eight["Oracle"]["velocity_rmse"] < min(eight["IMM"]["velocity_rmse"], eight["CA Kalman filter"]["velocity_rmse"])


def test_calibration_control_puts_correct_filters_near_nees_4(two_runs):
    out, _ = two_runs
    results = json.loads((out / "metrics.json").read_text())["results"]
    for name in ("CA Kalman filter", "IMM", "Oracle"):
        calibrated = results[name]["calibration"]["nees_mean"]
        assert 3.2 <= calibrated <= 4.8, (name, calibrated)
        assert results[name]["validation"]["nees_mean"] > 2 * calibrated  # the real measurements' excess
        real = results[name]["validation"]
        assert real["nees_position_mean"] > real["nees_velocity_mean"]  # the contour offset dominates it


def test_the_imm_beats_the_measurement_it_is_fed(two_runs):
    out, _ = two_runs
    results = json.loads((out / "metrics.json").read_text())["results"]
    for split in ("validation", "eight_continuous", "follow_continuous", "eight", "follow"):
        assert results["IMM"][split]["position_rmse"] <= 1.02 * results["Measurement"][split]["position_rmse"], split


def test_same_seed_same_metrics(two_runs):
    first, second = (json.loads((out / "metrics.json").read_text()) for out in two_runs)
    for run in (first, second):
        run.pop("created")
    assert first == second
    assert first["data"]["manifest_sha256"] and first["versions"]["torch"] and first["seed"] == 0


@pytest.mark.filterwarnings("ignore:.*no simulation.json")
def test_a_source_without_ground_truth_runs_the_rows_it_can(smoke_root, tmp_path):
    import shutil

    real = tmp_path / "real"
    shutil.copytree(smoke_root / "data", real / "data")  # the RadarScenes layout alone, as a real copy
    metrics = run_study("smoke", tmp_path / "out", seed=0, data=str(real), progress=False)
    results = metrics["results"]
    assert "Oracle" not in results and "IMM (tuned)" not in results and "KalmanNet (centre targets)" not in results
    assert all("calibration" not in r and "validation" not in r for r in results.values())
    assert results["KalmanNet"]["validation_centroid"]["position_rmse"] > 0
    assert not (tmp_path / "out" / "clusters").exists()  # one conversion, not two
    assert "Table I" in (tmp_path / "out" / "report.md").read_text()


def test_the_filters_on_raw_detections_have_their_rows_and_calibration(two_runs):
    """The IMM (EKF modes) and the CA EKF on the raw detections, on the same windows: the
    calibration's synthetic detections are described by R (per-update NIS of 3 dof near 3),
    and the report has their section."""
    out, _ = two_runs
    results = json.loads((out / "metrics.json").read_text())["results"]
    for name in ("IMM (raw detections)", "CA EKF (raw detections)"):
        assert set(results[name]) == set(results["IMM"]), name
        assert 2.7 <= results[name]["calibration"]["nis_update_mean"] <= 3.3, name
        assert results[name]["eight_continuous"]["position_rmse"] > 0
    assert "## Without the pre-fit: the filters on the raw radar detections" in (out / "report.md").read_text()

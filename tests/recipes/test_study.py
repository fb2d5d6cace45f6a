"""The smoke study end to end: three splits by sequence, seeds, tables, figures, numbers that
match metrics.json, physics, determinism."""

import json
import re

import pyarrow.parquet as pq
import pytest

from recipes.paper import four_digits
from recipes.report import ALL_FIELDS, COMPONENTS, CONSISTENCY_FIELDS, HELD_OUT_FIELDS
from recipes.protocol import INIT_SEED_OFFSET, PRESETS
from recipes.study import run_study

SPLITS = ("train", "validation", "test")


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The smoke preset's two seeds (0 and 1), and seed 1 alone: the second seed of a run is
    the run of that seed alone (its own world and initialisation, whatever ran beside it)."""
    both = tmp_path_factory.mktemp("study_seeds")
    alone = tmp_path_factory.mktemp("study_seed_1")
    assert PRESETS["smoke"].seeds == 2
    run_study("smoke", both, seed=0, progress=False)
    run_study("smoke", alone, seed=1, seeds=1, progress=False)
    return both, alone


def _metrics(out) -> dict:
    return json.loads((out / "metrics.json").read_text())


def _tables(report: str) -> dict[str, list[list[str]]]:
    """Markdown tables by the heading above them ("" before the first), rows as cell lists
    (bold stripped)."""
    tables, heading, rows = {}, "", []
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


def _cell(entry: dict, field: str) -> str:
    """How the report prints one metric of two or more seeds: mean [min, max]."""
    values = entry[f"{field}_per_seed"]
    if entry.get(field) is None or None in values:
        return four_digits(entry.get(field))
    return f"{four_digits(entry[field])} [{four_digits(min(values))}, {four_digits(max(values))}]"


def _check_cell(cell: str, entry: dict, field: str) -> None:
    """A report cell is the metric's mean over seeds with its range over them."""
    match = re.fullmatch(r"(\S+) \[(\S+), (\S+)\]", cell)
    if entry.get(field) is None or None in entry[f"{field}_per_seed"]:
        assert cell == "–", (cell, field)
        return
    assert match, (cell, field)
    mean, low, high = match.groups()
    values = entry[f"{field}_per_seed"]
    assert (mean, low, high) == (four_digits(entry[field]), four_digits(min(values)), four_digits(max(values))), (cell, field)


def test_report_has_the_three_tables_and_the_figures(two_runs):
    out, _ = two_runs
    report = (out / "report.md").read_text()
    tables = _tables(report)
    assert any(h.startswith("Table I:") and "test_centroid" in h for h in tables)
    assert any(h.startswith("Table II:") and "eight_continuous" in h for h in tables)
    assert any(h.startswith("Table III:") and "follow_continuous" in h for h in tables)
    assert any(h.startswith("Calibration control") for h in tables)
    # The paper's numbers beside the study's (mean [min, max] over the seeds), its conclusions
    # checked one by one.
    results = _metrics(out)["results"]
    section = report[report.index("### Table II"):report.index("### Table III")]
    row = next(line for line in section.splitlines() if line.startswith("| RMSE position (m)"))
    study = {name: _cell(results[name]["eight_continuous"], "position_rmse") for name in ("KalmanNet", "IMM")}
    assert row == f"| RMSE position (m) | 1.23 | {study['KalmanNet']} | 1.08 | {study['IMM']} |"
    assert "(the study's split `test_centroid`)" in report
    conclusions = next(rows for h, rows in tables.items() if h.startswith("The paper's headline conclusions"))
    assert conclusions[0] == ["claim", "paper", "study", "verdict"] and len(conclusions) == 10
    assert {row[-1] for row in conclusions[1:]} <= {"agrees", "disagrees", "not resolved", "–"}
    assert all(row[2].endswith(" of 2 seeds") for row in conclusions[1:])
    for scene in ("eight", "follow"):
        for figure in ("trajectory", "rmse", "covariance_volume", "nees_nis"):
            path = out / "figures" / f"{scene}_{figure}.png"
            assert path.stat().st_size > 5000
            assert f"figures/{path.name}" in report


def test_every_number_in_the_report_is_the_one_in_metrics_json(two_runs):
    out, _ = two_runs
    results = _metrics(out)["results"]
    tables = _tables((out / "report.md").read_text())
    checked = 0
    for heading, rows in tables.items():
        header, body = rows[0], rows[1:]
        if heading.startswith("Every estimator") or heading.startswith("Consistency on the test split"):
            fields = [f for f, _ in (ALL_FIELDS if heading.startswith("Every") else CONSISTENCY_FIELDS)]
            for split, name, *values in body:
                for field, value in zip(fields, values, strict=True):
                    _check_cell(value, results[name][split], field)
                    checked += 1
        elif heading.startswith("Table I:"):
            for name, *values in body:
                for field, value in zip([f for f, _ in HELD_OUT_FIELDS], values, strict=True):
                    _check_cell(value, results[name]["test_centroid"], field)
                    checked += 1
        elif heading.startswith("Table II") or heading.startswith("Table III"):
            scene = re.search(r"`(\w+)`", heading).group(1)
            fields = [f"{q}_rmse" for q in ("position", "velocity", "acceleration")]
            fields += [f"mae_{c}" for c in COMPONENTS] + [f"sigma_{c}" for c in COMPONENTS]
            for field, (_, *values) in zip(fields, body, strict=True):
                for name, value in zip(header[1:], values, strict=True):
                    _check_cell(value, results[name][scene], field)
                    checked += 1
    assert checked > 300
    drives = next(rows for h, rows in tables.items() if h.startswith("Consistency on the test split"))
    assert {row[0] for row in drives[1:]} == {"test", "eight_continuous", "follow_continuous"}
    assert {"IMM", "KalmanNet", "Measurement"} <= {row[1] for row in drives[1:]}


def test_metrics_json_holds_each_seed_and_their_mean(two_runs):
    out, _ = two_runs
    metrics = _metrics(out)
    assert metrics["seeds"] == [0, 1] and metrics["seed"] == 0
    assert metrics["init_seeds"] == [INIT_SEED_OFFSET, INIT_SEED_OFFSET + 1]
    assert len(set(metrics["data"]["manifest_sha256_per_seed"])) == 2  # each seed its own world
    checked = 0
    for name, splits in metrics["results"].items():
        assert {"test", "test_centroid", "validation", "eight_continuous"} <= set(splits) or name == "Oracle", name
        for split, entry in splits.items():
            for field, value in entry.items():
                if field.endswith("_per_seed"):
                    continue
                values = entry[f"{field}_per_seed"]
                assert len(values) == 2
                if None in values:
                    assert value is None
                    continue
                assert value == pytest.approx(sum(values) / 2, rel=1e-3, abs=1e-12), (name, split, field)
                checked += 1
    assert checked > 1000
    # Every trained row has its best and last epoch per seed, in metrics.json and the report.
    trained = metrics["config"]["trained"]
    assert set(trained) == {"KalmanNet", "IMM (tuned)", "KalmanNet (centre targets)"}
    table = _tables((out / "report.md").read_text())
    training = next(rows for h, rows in table.items() if h.startswith("Training"))
    for name, info in trained.items():
        assert [s["data_seed"] for s in info["seeds"]] == [0, 1]
        for index, run in enumerate(info["seeds"]):
            assert 0 <= run["best_epoch"] < run["epochs_run"] <= info["max_epochs"]
            # KalmanNet's learning rate ramps up over its first epoch; the IMM's does not.
            first_epoch = -(-metrics["data"]["windows_per_seed"]["train"][index] // PRESETS["smoke"].batch_size)
            assert run["warmup_steps"] == (0 if name == "IMM (tuned)" else first_epoch)
            assert [name, str(run["data_seed"]), str(run["init_seed"]), info["targets"], str(run["epochs_run"]),
                    str(run["best_epoch"])] in [row[:6] for row in training]


def test_the_test_split_is_held_out_by_sequence(two_runs):
    """train, validation and test are disjoint by sequence (each seed's world), the data says
    which sequences each has, and nothing trains or selects on test: the trainer read train
    and validation only (its validation loss is the validation split's)."""
    out, _ = two_runs
    data = _metrics(out)["data"]
    assert data["sequences"]["test"] == ["sequence_4"] and data["sequences"]["validation"] == ["sequence_3"]
    for seed in (0, 1):
        for folder in ("clusters", "clusters_centroid"):
            root = out / f"seed_{seed}" / folder
            manifest = json.loads((root / "manifest.json").read_text())
            by_split = {split: set(manifest["splits"][split]["sequences"]) for split in SPLITS}
            read = {split: set(pq.read_table(root / split, columns=["sequence"]).column("sequence").to_pylist())
                    for split in SPLITS}
            assert read == by_split and all(read.values())
            assert not read["train"] & read["validation"] and not (read["train"] | read["validation"]) & read["test"]
            assert manifest["parameters"]["pad_splits"] == ["test", "eight", "follow"]
    assert data["windows"]["test"] > 0


def test_the_held_out_splits_keep_at_least_95_percent_of_their_clusters(two_runs):
    out, _ = two_runs
    data = _metrics(out)["data"]
    for split in ("test", "eight", "follow"):
        assert data["clusters_kept"][split] >= 0.95, split
        assert min(data["clusters_kept_per_seed"][split]) >= 0.95, split
    assert set(data["clusters_kept"]) == {"train", "validation", "test", "eight", "follow"}
    kept = next(rows for h, rows in _tables((out / "report.md").read_text()).items() if rows[0][:3] == ["split", "windows", "clusters kept"])
    assert {row[0] for row in kept[1:]} == set(data["clusters_kept"])


def test_on_eight_the_physics_orders_the_filters(two_runs):
    out, _ = two_runs
    eight = {name: r["eight_continuous"] for name, r in _metrics(out)["results"].items()}
    assert eight["IMM"]["velocity_rmse"] < eight["CA Kalman filter"]["velocity_rmse"]
    assert eight["Oracle"]["velocity_rmse"] < min(eight["IMM"]["velocity_rmse"], eight["CA Kalman filter"]["velocity_rmse"])


def test_calibration_control_puts_correct_filters_near_nees_4(two_runs):
    out, _ = two_runs
    results = _metrics(out)["results"]
    for name in ("CA Kalman filter", "IMM", "Oracle"):
        calibrated = results[name]["calibration"]["nees_mean"]
        assert 3.2 <= calibrated <= 4.8, (name, calibrated)
        assert results[name]["test"]["nees_mean"] > 2 * calibrated  # the real measurements' excess
        real = results[name]["test"]
        assert real["nees_position_mean"] > real["nees_velocity_mean"]  # the contour offset dominates it


def test_the_imm_beats_the_measurement_it_is_fed(two_runs):
    out, _ = two_runs
    results = _metrics(out)["results"]
    for split in ("test", "eight_continuous", "follow_continuous", "eight", "follow"):
        assert results["IMM"][split]["position_rmse"] <= 1.02 * results["Measurement"][split]["position_rmse"], split


def test_a_seed_alone_gives_that_seeds_numbers(two_runs):
    """Seed 1 run alone gives the numbers seed 1 has in the two-seed run: its own world, its own
    initialisation (the untrained rows, rolled out over both seeds' windows at once there,
    agree to the last printed digit but for float rounding)."""
    both, alone = (_metrics(out) for out in two_runs)
    assert alone["seeds"] == [1] and alone["init_seeds"] == [INIT_SEED_OFFSET + 1]
    assert alone["data"]["manifest_sha256"] == both["data"]["manifest_sha256_per_seed"][1]
    assert alone["config"]["trained"]["KalmanNet"]["seeds"][0] == both["config"]["trained"]["KalmanNet"]["seeds"][1]
    compared = 0
    for name, splits in alone["results"].items():
        for split, entry in splits.items():
            for field, value in entry.items():
                if field.endswith("_per_seed"):
                    continue
                assert entry[f"{field}_per_seed"] == [value]
                other = both["results"][name][split][f"{field}_per_seed"][1]
                assert (value is None) == (other is None), (name, split, field)
                if value is not None:
                    assert value == pytest.approx(other, rel=2e-3, abs=1e-9), (name, split, field)
                    compared += 1
    assert compared > 1000
    assert alone["data"]["manifest_sha256"] and alone["versions"]["torch"]


@pytest.mark.filterwarnings("ignore:.*no simulation.json")
def test_a_source_without_ground_truth_or_test_sequences_runs_the_rows_it_can(smoke_root, tmp_path):
    """A real RadarScenes copy: train and validation only, no ground truth. Every other
    validation sequence becomes the held-out test split; the rows that need the truth are left
    out."""
    import shutil

    real = tmp_path / "real"
    shutil.copytree(smoke_root / "data", real / "data")  # the RadarScenes layout alone, as a real copy
    path = real / "data" / "sequences.json"
    content = json.loads(path.read_text())
    for entry in content["sequences"].values():  # real RadarScenes has no test category
        entry["category"] = "validation" if entry["category"] == "test" else entry["category"]
    path.write_text(json.dumps(content))
    metrics = run_study("smoke", tmp_path / "out", seed=0, seeds=1, data=str(real), progress=False)
    results = metrics["results"]
    assert metrics["data"]["sequences"]["validation"] == ["sequence_3"] and metrics["data"]["sequences"]["test"] == ["sequence_4"]
    assert metrics["data"]["parameters"]["test_from_validation"] is True
    assert "Oracle" not in results and "IMM (tuned)" not in results and "KalmanNet (centre targets)" not in results
    assert all("calibration" not in r and "test" not in r and "validation" not in r for r in results.values())
    assert results["KalmanNet"]["test_centroid"]["position_rmse"] > 0
    assert not (tmp_path / "out" / "clusters").exists()  # one conversion, not two
    report = (tmp_path / "out" / "report.md").read_text()
    assert "Table I" in report and "every other validation sequence" in report


def test_the_filters_on_raw_detections_have_their_rows_and_calibration(two_runs):
    """The IMM (EKF modes) and the CA EKF on the raw detections, on the same windows: the
    calibration's synthetic detections are described by R (per-update NIS of 3 dof near 3),
    and the report has their section."""
    out, _ = two_runs
    results = _metrics(out)["results"]
    for name in ("IMM (raw detections)", "CA EKF (raw detections)"):
        assert set(results[name]) == set(results["IMM"]), name
        assert 2.7 <= results[name]["calibration"]["nis_update_mean"] <= 3.3, name
        assert results[name]["eight_continuous"]["position_rmse"] > 0
    assert "## Without the pre-fit: the filters on the raw radar detections" in (out / "report.md").read_text()

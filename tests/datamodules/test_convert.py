"""Conversion to Parquet windows: accounting, schema, masks, frames, targets, resumability."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from datamodules import convert as convert_module
from datamodules import geometry, schema
from datamodules.convert import convert_dataset
from datamodules.sequence_windows import DROP_REASONS
from datamodules.radarscenes import RadarScenes
from datamodules.schema import as_arrays, read_split


def _all(dst):
    return {split: as_arrays(read_split(dst, split)) for split in schema.SPLITS}


def test_every_point_is_accounted_for(smoke_root, smoke_clusters):
    dst, manifest = smoke_clusters
    points = manifest["points"]
    assert set(points["dropped"]) == set(DROP_REASONS)
    assert points["read"] == points["kept"] + sum(points["dropped"].values())
    dataset = RadarScenes(smoke_root)
    assert points["read"] == sum(dataset.read_sequence(n).rows_total for n in dataset.sequence_names())
    for stats in manifest["sequences"]:
        p = stats["points"]
        assert p["read"] == p["kept"] + sum(p["dropped"].values())
    arrays = _all(dst)
    # Kept points are exactly the detections of the clusters written as real steps.
    assert points["kept"] == sum(int(a["cluster_size"][a["step_mask"]].sum()) for a in arrays.values())
    assert points["selected"] == sum(int(a["n_points"].sum()) for a in arrays.values())
    assert manifest["windows"] == sum(len(np.unique(a["window_id"])) for a in arrays.values())
    assert points["dropped"]["static"] > 0 and points["dropped"]["other_label"] > 0
    assert json.loads((dst / "manifest.json").read_text()) == manifest


def test_splits_keep_the_test_drives_apart(smoke_clusters):
    dst, manifest = smoke_clusters
    assert manifest["splits"]["eight"]["sequences"] == ["sequence_eight"]
    assert manifest["splits"]["follow"]["sequences"] == ["sequence_follow"]
    assert manifest["splits"]["test"]["sequences"] == ["sequence_4"]
    arrays = _all(dst)
    train_val = set(arrays["train"]["sequence"]) | set(arrays["validation"]["sequence"])
    assert not train_val & {"sequence_eight", "sequence_follow"}
    # train, validation and test: disjoint by sequence (so by track, window and scan).
    by_split = {split: set(arrays[split]["sequence"]) for split in ("train", "validation", "test")}
    assert all(by_split.values())
    assert not by_split["train"] & by_split["validation"] and not (by_split["train"] | by_split["validation"]) & by_split["test"]
    ids = np.concatenate([a["window_id"] for a in arrays.values()])
    assert len(np.unique(ids)) * 20 == len(ids)  # unique across the dataset, K rows each
    for split, a in arrays.items():
        assert set(a["split"]) == {split}


def test_window_structure_dt_and_init(smoke_clusters):
    dst, _ = smoke_clusters
    a = as_arrays(read_split(dst, "train"))
    K = 20
    n = len(a["step"])
    assert n % K == 0 and n > 0
    np.testing.assert_array_equal(a["step"], np.tile(np.arange(K), n // K))
    np.testing.assert_array_equal(a["window_id"].reshape(-1, K), a["window_id"].reshape(-1, K)[:, :1].repeat(K, 1))
    assert np.all(a["is_init"] == (a["step"] == 0))
    assert np.all(a["dt"][a["step"] == 0] == 0)
    ts = a["timestamp"].reshape(-1, K)
    np.testing.assert_allclose(a["dt"].reshape(-1, K)[:, 1:], np.diff(ts, axis=1) * 1e-6, rtol=1e-6)
    assert np.all(np.diff(ts, axis=1) > 0)
    assert np.all(a["step_mask"])  # tail="drop": no padding
    tracks = a["track_id"].reshape(-1, K)
    assert np.all(tracks == tracks[:, :1])


def test_measurements_covariances_and_masks(smoke_clusters):
    dst, _ = smoke_clusters
    for split, a in _all(dst).items():
        pm, R, z = a["point_mask"], a["R"].astype(np.float32), a["z"]
        np.testing.assert_array_equal(pm.sum(1), a["n_points"])
        assert set(np.unique(a["n_points"][a["step_mask"]])) <= {1, 3, 4}
        np.testing.assert_array_equal(R, np.swapaxes(R, -1, -2))
        np.linalg.cholesky(R.reshape(-1, 4, 4))  # every slot, real or padded, is SPD in float32
        assert np.all(z[~pm] == 0)
        assert np.allclose(R[~pm], np.eye(4))
        single = a["cluster_size"] == 1
        assert np.all(a["n_points"][single] == 1) and np.all(a["velocity_rank"][single] == 1)
        # A single detection's velocity is radial: along its line of sight from the ego.
        v = z[single, 0, 2:]
        Rv = R[single, 0, 2:, 2:]
        eig = np.linalg.eigvalsh(Rv.astype(np.float64))
        assert np.all(eig[:, 1] >= 900.0 * 0.99)  # the tangential direction: (30 m/s)^2
        # The mean point is the mean of the selected raw points.
        multi = a["n_points"] >= 3
        raw = a["n_points"][multi] - 1
        zs = z[multi]
        mean = np.array([zs[i, : raw[i], :2].mean(0) for i in range(len(zs))])
        np.testing.assert_allclose(zs[np.arange(len(zs)), raw, :2], mean, atol=1e-3)
        assert split and np.isfinite(v).all()


def test_targets_come_from_ground_truth_with_the_manoeuvre(smoke_root, smoke_clusters):
    dst, manifest = smoke_clusters
    assert manifest["targets"]["centroid"] == 0 and manifest["targets"]["ground_truth"] > 0
    a = as_arrays(read_split(dst, "eight"))
    assert np.all(a["target_mask"]) and np.all(a["target_source"] == schema.TARGET_GROUND_TRUTH)
    assert set(np.unique(a["manoeuvre"])) <= {5, 6}
    # The target is the centre of the car driving the eight: within its box of the detections.
    err = np.linalg.norm(a["z"][:, 0, :2] - a["target_state"][:, :2], axis=1)
    assert np.percentile(err, 95) < 4.0
    # Independent re-interpolation of the ground truth at the step timestamps.
    gt = pq.read_table(smoke_root / "ground_truth" / "sequence_eight.parquet")
    t = gt.column("timestamp").to_numpy()
    np.testing.assert_allclose(a["target_state"][:, 0], np.interp(a["timestamp"], t, gt.column("x").to_numpy()), atol=1e-4)
    np.testing.assert_allclose(a["target_state"][:, 5], np.interp(a["timestamp"], t, gt.column("ay").to_numpy()), atol=1e-4)
    # Range to the ego: the eight is 12-48 m ahead of a parked ego at the origin.
    np.testing.assert_allclose(a["target_range"], np.hypot(a["target_state"][:, 0], a["target_state"][:, 1]), rtol=1e-5)


@pytest.mark.filterwarnings("ignore:.*no simulation.json")
def test_centroid_targets_without_ground_truth(smoke_root, tmp_path):
    manifest = convert_dataset(smoke_root, tmp_path / "c", window=20, sequences=["sequence_1"],
                               ground_truth_dir=tmp_path / "nowhere")
    assert manifest["targets"]["ground_truth"] == 0 and manifest["targets"]["centroid"] > 0
    a = as_arrays(read_split(tmp_path / "c", "train"))
    assert np.all(a["target_mask"][:, :2]) and not a["target_mask"][:, 2:].any()
    assert np.all(a["target_state"][:, 2:] == 0)
    assert np.all(a["target_source"] == schema.TARGET_CENTROID)


def test_car_frame_is_the_sequence_frame_seen_from_the_ego(smoke_root, smoke_clusters, tmp_path):
    seq_a = as_arrays(read_split(smoke_clusters[0], "follow"))
    manifest = convert_dataset(smoke_root, tmp_path / "car", window=20, frame="car", sequences=["sequence_follow"])
    car_a = as_arrays(read_split(tmp_path / "car", "follow"))
    assert manifest["parameters"]["frame"] == "car"
    np.testing.assert_array_equal(seq_a["timestamp"], car_a["timestamp"])
    x, y = geometry.sequence_to_car(seq_a["z"][..., 0], seq_a["z"][..., 1], seq_a["ego_x"][:, None],
                                    seq_a["ego_y"][:, None], seq_a["ego_yaw"][:, None].astype(np.float64))
    pm = seq_a["point_mask"]
    np.testing.assert_allclose(x[pm], car_a["z"][..., 0][pm], atol=2e-2)
    np.testing.assert_allclose(y[pm], car_a["z"][..., 1][pm], atol=2e-2)
    vx, vy = geometry.rotate(seq_a["z"][..., 2], seq_a["z"][..., 3], -seq_a["ego_yaw"][:, None].astype(np.float64))
    np.testing.assert_allclose(vx[pm], car_a["z"][..., 2][pm], atol=2e-3)
    np.testing.assert_allclose(car_a["target_range"], seq_a["target_range"], rtol=1e-4)


def test_padded_tails_are_masked(smoke_root, tmp_path):
    manifest = convert_dataset(smoke_root, tmp_path / "pad", window=30, tail="pad", min_tail=5, sequences=["sequence_1"])
    a = as_arrays(read_split(tmp_path / "pad", "train"))
    assert manifest["padded_steps"] == int((~a["step_mask"]).sum()) > 0
    pad = ~a["step_mask"]
    assert not a["point_mask"][pad].any() and not a["target_mask"][pad].any()
    assert np.all(a["n_points"][pad] == 0) and np.all(a["dt"][pad] == 0)
    windows = a["step_mask"].reshape(-1, 30)
    # Padding only at the end of a window, and a padded window has at least min_tail steps.
    assert np.all(np.diff(windows.astype(int), axis=1) <= 0)
    assert windows.sum(1).min() >= 5
    assert manifest["points"]["read"] == manifest["points"]["kept"] + sum(manifest["points"]["dropped"].values())


def test_pad_splits_keep_the_short_tracks_and_tails_of_those_splits_only(smoke_root, smoke_clusters, tmp_path):
    """``pad_splits`` pads the tails of the held-out splits (the study's test split and drives)
    whatever ``tail`` says: they keep at least 95% of their clusters, the other splits are
    converted exactly as with ``tail="drop"``."""
    padded = ("test", "eight", "follow")
    manifest = convert_dataset(smoke_root, tmp_path / "p", window=20, min_tail=3, pad_splits=padded)
    assert manifest["parameters"]["pad_splits"] == list(padded)
    dropped = smoke_clusters[1]
    for split, entry in manifest["splits"].items():
        kept = entry["clusters_in_windows"] / entry["clusters"]
        assert entry["clusters"] == dropped["splits"][split]["clusters"]
        if split in padded:
            assert kept >= 0.95, split
            assert entry["clusters_in_windows"] >= dropped["splits"][split]["clusters_in_windows"], split
        else:
            assert entry["clusters_in_windows"] == dropped["splits"][split]["clusters_in_windows"], split
            assert pq.read_table(tmp_path / "p" / split / f"{entry['sequences'][0]}.parquet").equals(
                pq.read_table(smoke_clusters[0] / split / f"{entry['sequences'][0]}.parquet")), split
    test = as_arrays(read_split(tmp_path / "p", "test"))
    windows = test["step_mask"].reshape(-1, 20)
    assert not windows.all() and windows.sum(1).min() >= 3  # padded windows, each with >= min_tail steps
    with pytest.raises(ValueError, match="pad_splits must be a tuple of split names"):
        convert_dataset(smoke_root, tmp_path / "q", window=20, pad_splits=("tset",))


def test_the_cli_passes_pad_splits_and_test_from_validation(smoke_root, tmp_path, capsys):
    from datamodules.cli import main

    dst = tmp_path / "cli"
    assert main(["convert", str(smoke_root), str(dst), "--window", "20", "--min-tail", "3", "--pad-split", "test",
                 "--pad-split", "eight", "--sequence", "sequence_4", "--no-progress"]) == 0
    manifest = json.loads((dst / "manifest.json").read_text())
    assert manifest["parameters"]["pad_splits"] == ["test", "eight"] and manifest["parameters"]["min_tail"] == 3
    assert main(["convert", str(smoke_root), str(tmp_path / "refused"), "--test-from-validation", "--no-progress"]) == 1
    assert "has test sequences already" in capsys.readouterr().err


def _write_sequences(root, categories: dict[str, str]):
    (root / "data").mkdir(parents=True)
    entries = {name: {"category": category} for name, category in categories.items()}
    (root / "data" / "sequences.json").write_text(json.dumps({"n_sequences": len(entries), "sequences": entries}))
    return RadarScenes(root)


def test_a_source_without_test_sequences_splits_validation_every_other_sequence(tmp_path):
    """Real RadarScenes has train and validation only: with ``test_from_validation`` the 2nd,
    4th, ... validation sequence in natural name order become ``test`` (sequence_2 before
    sequence_10), the others stay ``validation``."""
    from datamodules.conversion_inputs import sequence_splits

    names = {"sequence_1": "train", "sequence_10": "validation", "sequence_2": "validation", "sequence_7": "train",
             "sequence_3": "validation", "sequence_21": "validation", "sequence_4": "validation"}
    dataset = _write_sequences(tmp_path / "real", names)
    assert sequence_splits(dataset) == names  # by default, each sequence's category
    splits = sequence_splits(dataset, test_from_validation=True)
    # validation in natural order: 2, 3, 4, 10, 21 -> validation 2, 4, 21; test 3, 10.
    assert {n for n, s in splits.items() if s == "validation"} == {"sequence_2", "sequence_4", "sequence_21"}
    assert {n for n, s in splits.items() if s == "test"} == {"sequence_3", "sequence_10"}
    assert {n for n, s in splits.items() if s == "train"} == {"sequence_1", "sequence_7"}
    with pytest.raises(ValueError, match="at least two validation sequences"):
        sequence_splits(_write_sequences(tmp_path / "one", {"sequence_1": "train", "sequence_2": "validation"}), True)
    with pytest.raises(ValueError, match="has test sequences already"):
        sequence_splits(_write_sequences(tmp_path / "own", {"sequence_1": "validation", "sequence_2": "validation",
                                                            "sequence_3": "test"}), True)


def test_test_from_validation_converts_every_other_validation_sequence_into_test(smoke_root, tmp_path):
    real = tmp_path / "real"
    shutil.copytree(smoke_root / "data", real / "data")
    path = real / "data" / "sequences.json"
    content = json.loads(path.read_text())
    for entry in content["sequences"].values():  # as real RadarScenes: no test category
        entry["category"] = "validation" if entry["category"] == "test" else entry["category"]
    path.write_text(json.dumps(content))
    with pytest.warns(UserWarning):  # no simulation.json: the default noise
        manifest = convert_dataset(real, tmp_path / "c", window=20, test_from_validation=True,
                                   sequences=["sequence_3", "sequence_4"])
    assert manifest["splits"]["validation"]["sequences"] == ["sequence_3"]
    assert manifest["splits"]["test"]["sequences"] == ["sequence_4"]
    assert set(as_arrays(read_split(tmp_path / "c", "test"))["split"]) == {"test"}
    assert manifest["parameters"]["test_from_validation"] is True


def _tables(dst):
    return {p.relative_to(dst): pq.read_table(p) for p in sorted(dst.glob("*/*.parquet"))}


def test_interrupted_conversion_resumes_to_the_same_dataset(smoke_root, smoke_clusters, tmp_path, monkeypatch):
    reference, reference_manifest = smoke_clusters
    dst = tmp_path / "resumed"
    real = convert_module.convert_sequence
    calls = []

    def crash_on_third(dataset, name, index, options):
        calls.append(name)
        if len(calls) == 3:
            # Leave a half-written temporary file behind, as a killed process would.
            (dst / "validation").mkdir(parents=True, exist_ok=True)
            (dst / "validation" / f".{name}.parquet.tmp-999").write_bytes(b"PAR1 half")
            raise KeyboardInterrupt("simulated crash")
        return real(dataset, name, index, options)

    monkeypatch.setattr(convert_module, "convert_sequence", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        convert_dataset(smoke_root, dst, window=20)
    assert not (dst / "manifest.json").exists()
    assert len(list(dst.glob("*/*.parquet"))) == 2  # finished files only; nothing half-written looks done
    monkeypatch.setattr(convert_module, "convert_sequence", real)
    calls.clear()
    manifest = convert_dataset(smoke_root, dst, window=20)
    assert not list(dst.glob("*/.*.tmp-*"))
    got, want = _tables(dst), _tables(reference)
    assert got.keys() == want.keys()
    for key in want:
        assert got[key].equals(want[key]), key
    strip = lambda m: {k: v for k, v in m.items() if k != "source"}  # noqa: E731
    assert strip(manifest) == strip(reference_manifest)
    with pytest.raises(ValueError, match="other parameters"):
        convert_dataset(smoke_root, dst, window=25)


def test_parallel_workers_give_the_same_dataset(smoke_root, smoke_clusters, tmp_path):
    reference, reference_manifest = smoke_clusters
    manifest = convert_dataset(smoke_root, tmp_path / "par", window=20, workers=2)
    got, want = _tables(tmp_path / "par"), _tables(reference)
    assert got.keys() == want.keys() and all(got[k].equals(want[k]) for k in want)
    assert manifest["points"] == reference_manifest["points"]


def test_nan_rows_are_counted_in_the_manifest(smoke_root, tmp_path):
    import h5py

    root = tmp_path / "nan"
    shutil.copytree(smoke_root, root)
    path = root / "data" / "sequence_3" / "radar_data.h5"
    with h5py.File(path, "r+") as h5:
        data = h5["radar_data"][:]
        data["x_seq"][-11:] = np.nan
        h5["radar_data"][...] = data
    manifest = convert_dataset(root, tmp_path / "c", window=20, sequences=["sequence_3"])
    assert manifest["points"]["dropped"]["nan"] == 11
    assert manifest["points"]["read"] == manifest["points"]["kept"] + sum(manifest["points"]["dropped"].values())


def _kalman_update(x, P, z, R):
    """One textbook linear update with H = [I4 0] (numpy)."""
    H = np.eye(4, 6)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    return x + K @ (z - H @ x), (np.eye(6) - K @ H) @ P


def test_fused_points_carry_one_measurement(smoke_root, tmp_path):
    convert_dataset(smoke_root, tmp_path / "f", window=20, sequences=["sequence_eight"])
    a = as_arrays(read_split(tmp_path / "f", "eight"))
    real = a["step_mask"]
    n, z, R = a["n_points"][real], a["z"][real].astype(np.float64), a["R"][real].astype(np.float64)
    rng = np.random.default_rng(0)
    checked = 0
    for i in np.flatnonzero(n > 1)[:200]:
        b = n[i]
        # Every point carries b times one covariance ...
        np.testing.assert_allclose(R[i, :b], np.broadcast_to(R[i, 0], R[i, :b].shape), rtol=1e-6)
        # ... so the b sequential updates equal one update with the mean point and R / b.
        A = rng.normal(size=(6, 6))
        x0, P0 = rng.normal(size=6), A @ A.T + 3 * np.eye(6)
        x, P = x0, P0
        for j in range(b):
            x, P = _kalman_update(x, P, z[i, j], R[i, j])
        fused = np.r_[z[i, :b - 1, :2].mean(0), z[i, 0, 2:]]
        x1, P1 = _kalman_update(x0, P0, fused, R[i, 0] / b)
        np.testing.assert_allclose(x, x1, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(P, P1, rtol=1e-6, atol=1e-6)
        checked += 1
    assert checked > 50


def test_independent_points_count_the_step_b_times(smoke_root, tmp_path):
    arrays = {}
    for mode in ("fused", "independent"):
        convert_dataset(smoke_root, tmp_path / mode, window=20, point_covariance=mode, sequences=["sequence_eight"])
        arrays[mode] = as_arrays(read_split(tmp_path / mode, "eight"))
    fused, naive = arrays["fused"], arrays["independent"]
    real = fused["step_mask"]
    np.testing.assert_array_equal(fused["z"], naive["z"])  # same points, other covariances
    n = fused["n_points"][real]
    information = lambda R, b: sum(np.linalg.inv(R[:, j].astype(np.float64)) * (j < b)[:, None, None] for j in range(4))
    fused_info, naive_info = information(fused["R"][real], n), information(naive["R"][real], n)
    # The velocity is one Doppler fit: the naive fusion holds b times its information.
    np.testing.assert_allclose(naive_info[:, 2:, 2:], fused_info[:, 2:, 2:] * n[:, None, None], rtol=1e-3)
    many = n > 2
    ratio = np.trace(naive_info[many, :2, :2], axis1=1, axis2=2) / np.trace(fused_info[many, :2, :2], axis1=1, axis2=2)
    assert ratio.min() > 1.5  # positions too: the mean is fused beside the points it averages


def test_contour_offset_variance_is_that_of_a_point_on_the_perimeter(smoke_root, tmp_path):
    from datamodules.conversion_inputs import ConvertOptions

    assert ConvertOptions(extent=(2.0, 2.0)).offset_variance == pytest.approx(2 / 3)  # square: E|d|^2 = 4/3
    # Monte Carlo: points uniform on the perimeter of a 4.5 x 1.8 rectangle.
    rng = np.random.default_rng(1)
    L, W = 4.5, 1.8
    u = rng.random(400_000) * 2 * (L + W)
    on_long = (u % (L + W)) < L
    along = np.where(on_long, (u % (L + W)) - L / 2, L / 2)
    across = np.where(on_long, W / 2, (u % (L + W)) - L - W / 2)
    assert ConvertOptions(extent=(L, W)).offset_variance == pytest.approx(np.mean(along**2 + across**2) / 2, rel=1e-2)
    arrays = {}
    for extent in ((0.0, 0.0), (L, W)):
        dst = tmp_path / f"extent{extent[0]}"
        convert_dataset(smoke_root, dst, window=20, extent=extent, sequences=["sequence_eight"])
        arrays[extent] = as_arrays(read_split(dst, "eight"))
    real = arrays[(0.0, 0.0)]["point_mask"]
    n = arrays[(0.0, 0.0)]["n_points"][..., None].repeat(4, -1)[real]
    added = (arrays[(L, W)]["R"] - arrays[(0.0, 0.0)]["R"])[real]
    expected = ConvertOptions(extent=(L, W)).offset_variance * n  # common to the points: b times R_fused's
    np.testing.assert_allclose(added[:, 0, 0], expected, rtol=1e-4)
    np.testing.assert_allclose(added[:, 1, 1], expected, rtol=1e-4)
    added[:, 0, 0] = added[:, 1, 1] = 0.0
    assert np.abs(added).max() == 0  # nothing else changes
    for cov in arrays[(L, W)]["R"][real]:
        np.linalg.cholesky(cov.astype(np.float32))  # positive definite even in float32


def test_centroid_targets_on_train_validation_and_test_only(smoke_root, tmp_path):
    convert_dataset(smoke_root, tmp_path / "c", window=20, targets="centroid",
                    sequences=["sequence_1", "sequence_4", "sequence_eight"])
    for split in ("train", "test"):  # the held-out test split is scored against centroids too (Table I)
        held = as_arrays(read_split(tmp_path / "c", split))
        assert np.all(held["target_source"][held["step_mask"]] == schema.TARGET_CENTROID), split
        assert not held["target_mask"][:, 2:].any()
    eight = as_arrays(read_split(tmp_path / "c", "eight"))  # a test drive keeps its ground truth
    assert np.all(eight["target_source"] == schema.TARGET_GROUND_TRUTH) and eight["target_mask"].all()


def test_foreign_data_without_noise_warns_that_simulator_defaults_are_used(smoke_root, tmp_path):
    with pytest.warns(UserWarning, match="no simulation.json and no noise given"):
        convert_dataset(smoke_root, tmp_path / "c", window=20, sequences=["sequence_1"], ground_truth_dir=tmp_path / "none")

"""Raw radar detections in the converted windows, and the DataModule streaming them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datamodules import schema
from datamodules.clusters import ClusterWindows, RadarClusterDataModule, continuous_tracks
from datamodules.schema import as_arrays, read_split
from estimators import ConstantAcceleration, KalmanFilter, RadarDetection, keys, rollout


def test_detections_are_the_selected_raw_points_seen_from_their_sensors(smoke_clusters):
    """Converting each detection back with its sensor's pose gives the Cartesian point the
    pre-fit used (same rows, same points), so range, azimuth and pose agree with each other."""
    dst, _ = smoke_clusters
    arrays = as_arrays(read_split(dst, "train"))
    mask = arrays["detection_mask"]
    # The detections are the raw points: all real points but the mean (the 4th slot, or the
    # slot after the raw ones).
    n_raw = np.where(arrays["n_points"] > 1, arrays["n_points"] - 1, arrays["n_points"])
    assert (mask.sum(-1) == n_raw).all() and not mask[:, 3].any()
    z, pose = arrays["detection_z"][mask], arrays["sensor_pose"][mask]
    bearing = z[:, 1] + pose[:, 2]
    cartesian = arrays["z"][mask][:, :2]
    np.testing.assert_allclose(pose[:, 0] + z[:, 0] * np.cos(bearing), cartesian[:, 0], atol=2e-3)
    np.testing.assert_allclose(pose[:, 1] + z[:, 0] * np.sin(bearing), cartesian[:, 1], atol=2e-3)
    # The compensated Doppler is the pre-fit's input: the fitted velocity explains it up to the spread.
    velocity = arrays["z"][mask][:, 2:]
    radial = velocity[:, 0] * np.cos(bearing) + velocity[:, 1] * np.sin(bearing)
    assert np.median(np.abs(radial - z[:, 2])) < 1.0
    assert (np.abs(z[:, 1]) <= np.pi).all()


def test_detection_noise_counts_the_shared_offset_once(smoke_root, tmp_path):
    """"fused": each of the b detections carries b times the contour offset's share, so the
    b updates count it once; "independent" once each. The sensor noise is the same in both."""
    fused = as_arrays(read_split(_convert(smoke_root, tmp_path / "fused", "fused"), "train"))
    naive = as_arrays(read_split(_convert(smoke_root, tmp_path / "naive", "independent"), "train"))
    mask = fused["detection_mask"]
    b = mask.sum(-1, keepdims=True).repeat(4, -1)[mask].astype(np.float64)
    range_fused, range_naive = fused["detection_R"][mask][:, 0, 0], naive["detection_R"][mask][:, 0, 0]
    sensor = 0.1**2  # the simulator's range noise (its metadata gives the converter the same)
    assert (range_naive > sensor + 1.0).all()  # the offset of a point on a 4.5 x 1.8 m contour
    np.testing.assert_allclose(range_fused - range_naive, (b - 1) * (range_naive - sensor), rtol=1e-4, atol=1e-5)
    R = fused["detection_R"][mask]
    assert (R[:, [0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]] == 0).all()  # diagonal
    assert (np.linalg.eigvalsh(R) > 0).all()


def _convert(root, dst, point_covariance):
    from datamodules.convert import convert_dataset

    convert_dataset(root, dst, window=20, point_covariance=point_covariance)
    return dst


def test_the_datamodule_streams_detections_for_an_ekf(smoke_clusters):
    dst, manifest = smoke_clusters
    window = manifest["parameters"]["window"]
    dm = RadarClusterDataModule(str(dst), batch_size=16, generate=False, measurement="detections", pin_memory=False,
                                precision="float64")
    dm.setup("test")
    assert dm.measurement_dim == RadarDetection().dim == 3
    batch = next(iter(dm.test_dataloader()[0]))
    assert batch[keys.MEASUREMENT_Z].shape == (16, window, schema.MAX_POINTS, 3)
    assert batch[keys.MEASUREMENT_SENSOR_POSE].shape == (16, window, schema.MAX_POINTS, 3)
    assert keys.MEASUREMENT_VELOCITY_RANK not in batch.keys(True)
    ekf = KalmanFilter(ConstantAcceleration(0.5), RadarDetection()).double()
    out = rollout(ekf, batch)
    real = batch[keys.STEP_MASK]
    error = (out[keys.POSTERIOR_STATE] - batch[keys.TARGET_STATE])[..., :2][real]
    assert error.norm(dim=-1).median() < 3.0  # tracks the targets
    tracks = continuous_tracks(str(dst), "eight", torch.float64, measurement="detections")
    assert tracks[keys.MEASUREMENT_R].shape[-2:] == (3, 3)
    assert torch.isfinite(rollout(ekf, tracks)[keys.POSTERIOR_STATE]).all()


def test_unknown_measurement_form_is_named(smoke_clusters):
    dst, _ = smoke_clusters
    with pytest.raises(ValueError, match="measurement: 'polar', expected one of"):
        RadarClusterDataModule(str(dst), measurement="polar")
    with pytest.raises(ValueError, match="measurement"):
        ClusterWindows(str(dst), "train", 20, 4, measurement="polar")


def test_a_dataset_converted_before_the_detections_is_refused(smoke_clusters, tmp_path):
    import json
    import shutil

    dst, _ = smoke_clusters
    old = tmp_path / "old"
    shutil.copytree(dst, old)
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["schema_version"] = 1
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"manifest.json: field 'schema_version' is 1, expected 2; reconvert"):
        RadarClusterDataModule(str(old), generate=False).setup("test")

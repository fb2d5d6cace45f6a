"""An estimator saved with its constructor settings comes back as the same filter: the same
class and settings, the same learned values and dtypes, the same outputs."""

import pytest
import torch

from estimators import (IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, KalmanNet,
                        OracleFilter, RadarDetection, SigmaPoints, UnscentedKalmanFilter, VisibleFace,
                        VisibleFaceDetection, config, keys, rollout)
from estimators.export import example_sequence

BUILDERS = {
    "KF-default": lambda: KalmanFilter(),
    "KF-CV-raw-detections": lambda: KalmanFilter(ConstantVelocity(noise_std=2.5, learnable=True),
                                                 RadarDetection(tangential_velocity_std=7.0),
                                                 initial_acceleration_std=1.5, validate=False),
    "UKF-visible-face-detections": lambda: UnscentedKalmanFilter(
        measurement=VisibleFaceDetection(length=4.0, width=2.0), alpha=0.8, kappa=1.0),
    "IMM-three-modes-visible-face": lambda: IMM(
        models=[ConstantVelocity(0.5), ConstantTurn(turn_rate=-0.4, learnable_turn_rate=True), ConstantAcceleration(3.0)],
        transition=torch.tensor([[0.8, 0.1, 0.1], [0.2, 0.7, 0.1], [0.05, 0.05, 0.9]]),
        initial_probabilities=[0.5, 0.25, 0.25], learnable_transition=True, measurement=VisibleFace(length=5.0)),
    "IMM-unscented-raw-detections": lambda: IMM(measurement=RadarDetection(), sigma_points=SigmaPoints(alpha=0.7)),
    "KalmanNet-scaled": lambda: KalmanNet(motion=ConstantVelocity(1.5), state_scale=[2.0, 2.0, 3.0, 3.0, 1.0, 1.0],
                                          in_mult=3, out_mult=10, zero_initial_gain=False),
    "oracle": lambda: OracleFilter(residual_std=0.2),
}


def _trained(estimator):
    """Every floating parameter and buffer moved off its constructed value, as training would."""
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for tensor in (*estimator.parameters(), *estimator.buffers()):
            if tensor.is_floating_point():
                finite = torch.isfinite(tensor)
                tensor[finite] += 0.05 * torch.rand(tensor[finite].shape, generator=generator, dtype=tensor.dtype)
    return estimator


def _outputs(estimator, dtype):
    seq = example_sequence(estimator, n_points=2, steps=6, dtype=dtype)  # with the truth the oracle reads
    with torch.no_grad():
        return rollout(estimator, seq)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("name", list(BUILDERS), ids=list(BUILDERS))
def test_a_saved_estimator_loads_as_the_same_filter(name, dtype, tmp_path):
    estimator = _trained(BUILDERS[name]()).to(dtype)
    config.save(estimator, tmp_path / "estimator.pt")
    loaded = config.load(tmp_path / "estimator.pt")
    assert type(loaded) is type(estimator)
    assert config.to_config(loaded) == config.to_config(estimator)
    saved, restored = estimator.state_dict(), loaded.state_dict()
    assert list(restored) == list(saved)
    for key in saved:
        assert restored[key].dtype == saved[key].dtype, key
        torch.testing.assert_close(restored[key], saved[key], rtol=0, atol=0, equal_nan=True, msg=key)
    for (key, parameter), (_, original) in zip(loaded.named_parameters(), estimator.named_parameters()):
        assert parameter.requires_grad == original.requires_grad, key
    expected, got = _outputs(estimator, dtype), _outputs(loaded, dtype)
    for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE):
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=0, equal_nan=True, msg=str(key))


def test_the_config_is_the_recipes_class_path_form():
    described = config.to_config(BUILDERS["KF-CV-raw-detections"]())
    assert described == {
        "class_path": "estimators.kalman.KalmanFilter",
        "init_args": {
            "motion": {"class_path": "estimators.motion.ConstantVelocity", "init_args": {"noise_std": 2.5, "learnable": True}},
            "measurement": {"class_path": "estimators.measurements.RadarDetection",
                            "init_args": {"tangential_velocity_std": 7.0}},
            "initial_acceleration_std": 1.5, "validate": False,
            "float64_fallback": True, "compile": False, "native": True}}  # the defaults too
    rebuilt = config.from_config(described)
    assert rebuilt.motion.noise_std.item() == pytest.approx(2.5) and rebuilt.validate is False


def test_a_parents_init_does_not_overwrite_the_subclass_settings():
    # UnscentedKalmanFilter and OracleFilter call KalmanFilter.__init__ with other arguments.
    ukf = config.to_config(UnscentedKalmanFilter(alpha=0.9))["init_args"]
    assert ukf["alpha"] == 0.9 and ukf["kappa"] == 0.0 and "native" not in ukf  # its own signature's
    assert config.to_config(OracleFilter(residual_std=0.3))["init_args"]["residual_std"] == 0.3


def test_the_record_is_a_snapshot_and_positional_settings_rebuild():
    transition = [[0.9, 0.1], [0.2, 0.8]]
    imm = IMM(models=[ConstantVelocity(), ConstantAcceleration()], transition=transition)
    transition[0][0] = 0.5  # the caller's list changes; the filter and its record do not
    assert config.to_config(imm)["init_args"]["transition"] == [[0.9, 0.1], [0.2, 0.8]]

    class Bank(ConstantVelocity):
        def __init__(self, *rates: float, noise_std: float = 1.0) -> None:
            super().__init__(noise_std=noise_std)
            self.rates = rates

    import sys
    module = sys.modules[__name__]
    module.Bank = Bank  # importable by class path, as a user's own model would be
    Bank.__qualname__ = "Bank"
    rebuilt = config.from_config(config.to_config(Bank(0.1, 0.2, noise_std=2.0)))
    assert rebuilt.rates == (0.1, 0.2) and float(rebuilt.noise_std) == pytest.approx(2.0)


def test_bad_files_and_configs_are_refused_by_name(tmp_path):
    checkpoint = tmp_path / "last.ckpt"
    torch.save({"state_dict": {}}, checkpoint)
    with pytest.raises(ValueError, match="last.ckpt.*not an estimator file"):
        config.load(checkpoint)
    (tmp_path / "text.pt").write_text("not a file torch wrote")
    with pytest.raises(ValueError, match="text.pt.*not a readable estimator file"):
        config.load(tmp_path / "text.pt")
    with pytest.raises(ValueError, match="'estimators.kalman.NoSuchFilter'.*no such class"):
        config.from_config({"class_path": "estimators.kalman.NoSuchFilter"})
    with pytest.raises(ValueError, match="'torch.nn.Linear' is not an estimator or model"):
        config.from_config({"class_path": "torch.nn.Linear", "init_args": {"in_features": 1, "out_features": 1}})
    with pytest.raises(ValueError, match="KalmanFilter.*do not fit its constructor"):
        config.from_config({"class_path": "estimators.kalman.KalmanFilter", "init_args": {"turn_rate": 1.0}})
    payload = torch.load(_saved(KalmanFilter(), tmp_path / "kf.pt"), weights_only=True)
    payload["config"] = config.to_config(IMM())
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(ValueError, match="mismatch.pt.*state dict does not fit estimators.imm.IMM"):
        config.load(tmp_path / "mismatch.pt")


def _saved(estimator, path):
    config.save(estimator, path)
    return path


def test_a_failed_save_keeps_the_earlier_file_whole(tmp_path):
    path = _saved(KalmanFilter(ConstantVelocity(noise_std=2.0)), tmp_path / "kf.pt")
    before = path.read_bytes()
    unsavable = KalmanFilter()
    unsavable.__dict__["_init_arguments"] = {"motion": object()}  # a setting no file can hold
    with pytest.raises(TypeError, match=r"KalmanFilter\(motion=...\): a object cannot be saved"):
        config.save(unsavable, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["kf.pt"]  # no temporary left behind

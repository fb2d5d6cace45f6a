"""A converted dataset is checked against its manifest before anything trains or evaluates on it."""

from __future__ import annotations

import shutil

import pytest

from datamodules.clusters import RadarClusterDataModule


@pytest.fixture
def dataset(smoke_clusters, tmp_path):
    root = tmp_path / "clusters"
    shutil.copytree(smoke_clusters[0], root)
    return root


def _setup(root):
    RadarClusterDataModule(str(root), generate=False).setup("fit")


def test_the_intact_dataset_passes(dataset):
    _setup(dataset)


def test_a_deleted_file_is_named_instead_of_shrinking_the_split(dataset):
    victim = sorted((dataset / "train").glob("*.parquet"))[0]
    victim.unlink()
    with pytest.raises(ValueError, match=rf"missing \['{victim.name}'\]"):
        _setup(dataset)


def test_a_foreign_file_is_named(dataset):
    shutil.copy(sorted((dataset / "train").glob("*.parquet"))[0], dataset / "train" / "stray.parquet")
    with pytest.raises(ValueError, match=r"not in the manifest \['stray.parquet'\]"):
        _setup(dataset)


def test_a_truncated_file_is_named(dataset):
    victim = sorted((dataset / "validation").glob("*.parquet"))[0]
    victim.write_bytes(victim.read_bytes()[:1000])
    with pytest.raises(ValueError, match=rf"{victim.name}: not a readable Parquet file"):
        _setup(dataset)


def test_a_manifest_that_is_not_json_is_named(dataset):
    (dataset / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"manifest.json: not valid JSON"):
        _setup(dataset)


def test_a_padded_conversion_passes_through_every_estimator(smoke_root, tmp_path):
    from datamodules.clusters import ClusterWindows
    from datamodules.convert import convert_dataset
    from estimators import IMM, KalmanFilter, KalmanNet, OracleFilter, rollout
    from estimators.metrics import EstimationMetrics

    manifest = convert_dataset(smoke_root, tmp_path / "pad", window=20, tail="pad", min_tail=5,
                               sequences=["sequence_1", "sequence_eight"])
    assert manifest["padded_steps"] > 0
    batch = next(iter(ClusterWindows(str(tmp_path / "pad"), "eight", window=20, batch_size=64)))
    assert not batch["step_mask"].all()
    for estimator in (KalmanFilter(), IMM(), KalmanNet(), OracleFilter(), KalmanFilter(native=False)):
        metric = EstimationMetrics()
        metric.update(rollout(estimator, batch).update(batch.select("target", "step_mask", "measurement", "is_init")))
        result = metric.compute()
        assert result["position_rmse"] == result["position_rmse"]  # a number, not NaN
        assert int(metric.position_count) == int(batch["step_mask"].sum())  # exactly the real steps scored


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("split, train", [("train", True), ("validation", False)])
def test_loaders_know_their_length(smoke_clusters, split, train, workers):
    dm = RadarClusterDataModule(str(smoke_clusters[0]), batch_size=4, num_workers=workers, generate=False, pin_memory=False)
    dm.setup("fit")
    loader = dm._loader(split, train=train)
    assert len(loader) == sum(1 for _ in loader) > 1


@pytest.mark.parametrize("limit", [0.5, 100], ids=["half", "more-than-the-split"])
def test_a_batch_limit_trains_its_share_and_still_validates(smoke_clusters, limit):
    # Without a length, a limit above the split's batches never saw the epoch end: no validation.
    import lightning as L

    from estimators import KalmanNet
    from recipes.task import EstimatorTask

    validated = []

    class Spy(L.Callback):
        def on_validation_epoch_end(self, trainer, module):
            validated.append(trainer.current_epoch)

    dm = RadarClusterDataModule(str(smoke_clusters[0]), batch_size=2, generate=False, pin_memory=False)
    trainer = L.Trainer(max_epochs=2, limit_train_batches=limit, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, callbacks=[Spy()], num_sanity_val_steps=0)
    trainer.fit(EstimatorTask(KalmanNet()), datamodule=dm)
    dm.setup("fit")
    batches = len(dm.train_dataloader())
    assert trainer.num_training_batches == (int(limit * batches) if isinstance(limit, float) else min(limit, batches))
    assert validated == [0, 1]


def test_a_file_with_other_windows_than_the_manifest_says_is_named(dataset):
    import pyarrow.parquet as pq

    victim = sorted((dataset / "train").glob("*.parquet"))[0]
    table = pq.read_table(victim)
    pq.write_table(table.slice(0, table.num_rows // 2 // 20 * 20), victim)  # whole windows, fewer of them
    with pytest.raises(ValueError, match=rf"{victim.name}: \d+ rows, but manifest.json says \d+ windows"):
        _setup(dataset)


def test_a_file_with_another_schema_is_named_even_when_it_is_not_the_first(dataset):
    import pyarrow as pa
    import pyarrow.parquet as pq

    victim = sorted((dataset / "train").glob("*.parquet"))[-1]
    table = pq.read_table(victim)
    index = table.schema.get_field_index("dt")
    pq.write_table(table.set_column(index, "dt", table.column("dt").cast(pa.float64())), victim)
    with pytest.raises(ValueError, match=rf"{victim.name}: field 'dt' is double, expected float"):
        _setup(dataset)

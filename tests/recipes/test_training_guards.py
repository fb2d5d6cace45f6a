"""Training never ends well on nothing: non-finite losses and gradients are skipped, counted,
warned about, and an epoch (or a study row) that trained nothing is an error naming the estimator."""

import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader

from estimators import ConstantAcceleration, KalmanFilter, keys
from estimators.losses import DistanceWeightedLoss
from estimators.testing import random_sequence
from recipes import study
from recipes.task import EstimatorTask


class NonFiniteLoss(DistanceWeightedLoss):
    """The position loss, made non-finite in value (``where="loss"``) or only in its gradient
    (``where="gradient"``: ``sqrt(x - x)`` is 0, its derivative infinite), on the batches
    ``bad`` picks by call count."""

    def __init__(self, where: str, bad=lambda call: True):
        super().__init__()
        self.where, self.bad, self.calls = where, bad, 0

    def forward(self, tensordict):
        loss = super().forward(tensordict)
        self.calls += 1
        if not (self.training and self.bad(self.calls)):
            return loss
        if self.where == "loss":
            return loss * float("nan")
        return loss + torch.sqrt(loss - loss.detach())


class Batches(L.LightningDataModule):
    def __init__(self, n: int = 4):
        super().__init__()
        self.batches = [random_sequence(batch=4, steps=6, n_points=2, seed=k) for k in range(n)]
        for batch in self.batches:
            batch[keys.STEP_MASK] = torch.ones(batch.batch_size, dtype=torch.bool)

    def train_dataloader(self):
        return DataLoader(self.batches, batch_size=None, collate_fn=lambda batch: batch)

    val_dataloader = train_dataloader

    def set_epoch(self, epoch: int) -> None:
        self.epochs = [*getattr(self, "epochs", []), epoch]


def _task(loss):
    return EstimatorTask(KalmanFilter(ConstantAcceleration(0.5, learnable=True)), loss=loss)


def _trainer(**kwargs):
    return L.Trainer(max_epochs=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                     enable_model_summary=False, num_sanity_val_steps=0, **kwargs)


@pytest.mark.parametrize("where", ["loss", "gradient"])
def test_an_epoch_that_trained_nothing_is_an_error_naming_the_estimator(where):
    task = _task(NonFiniteLoss(where))
    with pytest.raises(ValueError, match=rf"KalmanFilter.*every optimiser step of epoch 0 was skipped \(4 non-finite {where} of 4"):
        _trainer().fit(task, datamodule=Batches())
    assert task.skipped_steps == 4


def test_some_skipped_steps_are_counted_and_warned_and_training_goes_on():
    task = _task(NonFiniteLoss("gradient", bad=lambda call: call % 2 == 0))
    before = [p.detach().clone() for p in task.learnable_parameters()]
    trainer = _trainer()
    with pytest.warns(UserWarning, match=r"KalmanFilter: epoch 0 skipped 2 of 4 optimiser steps \(2 non-finite gradient\)"):
        trainer.fit(task, datamodule=Batches())
    assert task.skipped_steps == 4 and trainer.global_step == 4  # two epochs, half the steps each
    assert all(torch.isfinite(p).all() for p in task.learnable_parameters())
    assert any(not torch.equal(a, p.detach()) for a, p in zip(before, task.learnable_parameters()))


class NonFiniteValidation(DistanceWeightedLoss):
    def forward(self, tensordict):
        loss = super().forward(tensordict)
        return loss if self.training else loss * float("nan")


def test_a_study_row_without_a_best_checkpoint_is_an_error_naming_the_estimator(tmp_path):
    task = _task(NonFiniteValidation())
    with pytest.raises(ValueError, match=r"study's tuned KF \(estimators\.kalman\.KalmanFilter\) recorded no best checkpoint"):
        study.train(tmp_path, "tuned KF", task, Batches(), epochs=2, patience=2, progress=False)


def test_every_epoch_tells_the_data_its_number_for_its_own_shuffle_order():
    data = Batches()
    _trainer().fit(_task(DistanceWeightedLoss()), datamodule=data)
    assert data.epochs == [0, 1]


def test_parameters_named_in_parameter_learning_rates_take_steps_of_their_own_size():
    """Adam moves a parameter by at most about its learning rate a step: the turn rates
    (``omega``, 1e-3) move by at most 4 steps of it in 4 optimiser steps, the noise (0.1) by
    far more; a warm-up ramps each group to its own rate."""
    from estimators import IMM, ConstantTurn, ConstantVelocity

    imm = IMM(models=[ConstantVelocity(0.5, learnable=True), ConstantTurn(0.3, 0.5, learnable=True, learnable_turn_rate=True)])
    task = EstimatorTask(imm, learning_rate=0.1, parameter_learning_rates={"omega": 1e-3}, warmup_steps=2)
    start_omega, start_noise = float(imm.models[1].omega), float(imm.models[0].log_noise_std)
    trainer = L.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0)
    trainer.fit(task, datamodule=Batches())
    assert trainer.global_step == 4
    assert 0 < abs(float(imm.models[1].omega) - start_omega) <= 4 * 1e-3 * 1.01
    assert abs(float(imm.models[0].log_noise_std) - start_noise) > 0.05
    rates = sorted(group["lr"] for group in trainer.optimizers[0].param_groups)
    assert rates == pytest.approx([1e-3, 0.1])  # past the warm-up: each group at its own rate
    with pytest.raises(ValueError, match=r"parameter_learning_rates\['omega'\]"):
        EstimatorTask(imm, parameter_learning_rates={"omega": 0})

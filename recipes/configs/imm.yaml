# IMM over CV, CA, CT(+0.35 rad/s), CT(-0.35 rad/s), untuned as in the paper. Run `kalmanbench test`.
# To tune it (the "tuned IMM"), set learnable: true on the models (learnable_turn_rate: true on the turns)
# and learnable_transition: true; model.parameter_learning_rates gives the turn rates their own step size.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 20
  log_every_n_steps: 10
  default_root_dir: runs/imm
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: imm}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: imm}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitor: val/loss, save_last: true}
    - class_path: recipes.predictions.ParquetPredictionWriter
      init_args: {output_dir: runs/imm/predictions}
model:
  estimator:
    class_path: estimators.IMM
    init_args:
      learnable_transition: false
      models:
        - class_path: estimators.ConstantVelocity
          init_args: {noise_std: 0.5, learnable: false}
        - class_path: estimators.ConstantAcceleration
          init_args: {noise_std: 0.5, learnable: false}
        - class_path: estimators.ConstantTurn
          init_args: {turn_rate: 0.35, noise_std: 0.5, learnable: false, learnable_turn_rate: false}
        - class_path: estimators.ConstantTurn
          init_args: {turn_rate: -0.35, noise_std: 0.5, learnable: false, learnable_turn_rate: false}
  parameter_learning_rates: {omega: 0.01}
data:
  path: data/clusters
  batch_size: 64
  preset: default
  test_splits: [test, eight, follow]

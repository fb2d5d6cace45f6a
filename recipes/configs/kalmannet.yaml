# KalmanNet (architecture #2) trained with the paper's distance-weighted position loss and Adam.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 20
  log_every_n_steps: 10
  default_root_dir: runs/kalmannet
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: kalmannet}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: kalmannet}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitor: val/loss, save_last: true}
    - class_path: recipes.predictions.ParquetPredictionWriter
      init_args: {output_dir: runs/kalmannet/predictions}
model:
  estimator:
    class_path: estimators.KalmanNet
    init_args:
      motion:
        class_path: estimators.ConstantAcceleration
  learning_rate: 1.0e-3
  max_grad_norm: 1.0
data:
  path: data/clusters
  batch_size: 64
  preset: default
  test_splits: [test, eight, follow]

# Constant-acceleration Kalman filter. Nothing to learn: run `kalmanbench test|validate`.
# To tune its noise by gradient descent, set motion.init_args.learnable: true and run `fit`.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 20
  log_every_n_steps: 10
  default_root_dir: runs/kf
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: kf}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: kf}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitor: val/loss, save_last: true}
    - class_path: recipes.predictions.ParquetPredictionWriter
      init_args: {output_dir: runs/kf/predictions}
model:
  estimator:
    class_path: estimators.KalmanFilter
    init_args:
      motion:
        class_path: estimators.ConstantAcceleration
        init_args: {noise_std: 0.5, learnable: false}
data:
  path: data/clusters
  batch_size: 64
  preset: default
  test_splits: [test, eight, follow]

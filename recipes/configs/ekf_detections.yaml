# Constant-acceleration extended Kalman filter on the raw radar detections (range, azimuth,
# compensated Doppler, each with its sensor's pose) instead of the converter's Cartesian pre-fit.
# Nothing to learn: run `kalmanbench test|validate`; motion.init_args.learnable: true to tune it.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 20
  log_every_n_steps: 10
  default_root_dir: runs/ekf_detections
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: ekf_detections}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: ekf_detections}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitor: val/loss, save_last: true}
    - class_path: recipes.predictions.ParquetPredictionWriter
      init_args: {output_dir: runs/ekf_detections/predictions}
model:
  estimator:
    class_path: estimators.KalmanFilter
    init_args:
      motion:
        class_path: estimators.ConstantAcceleration
        init_args: {noise_std: 0.5, learnable: false}
      measurement:
        class_path: estimators.RadarDetection
        init_args: {tangential_velocity_std: 20.0}
data:
  path: data/clusters
  batch_size: 64
  preset: default
  test_splits: [test, eight, follow]
  measurement: detections

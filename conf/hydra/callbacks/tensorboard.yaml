# Log each finished job's metrics, figures and overrides to TensorBoard (ptsf_torch/app/tracking.py;
# needs the tracking extra: pip install "ptsf_torch[tracking]"). Enable with +hydra/callbacks=tensorboard;
# the run-folder lock of conf/config.yaml stays. log_dir null: <sweep or run dir>/tensorboard.
tensorboard:
  _target_: ptsf_torch.app.tracking.TensorBoardCallback
  log_dir: null
  images: true
  hparams: true

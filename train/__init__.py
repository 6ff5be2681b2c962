"""Estimators: learn the joint's orientation from its magnetic readings.

* :mod:`joint_calib.train.family` — the model-family protocol; :mod:`joint_calib.train.registry`
  — the families by name (one line each): :mod:`~joint_calib.train.window_models` (the MLP and the
  paper's window LSTM) and :mod:`~joint_calib.train.dvbf` (the Fusion DVBF), sharing the torch
  training loop of :mod:`~joint_calib.train.torch_family`; the torch modules are in
  :mod:`~joint_calib.train.models`, their numpy streaming engines in :mod:`~joint_calib.train.fast`.
* :mod:`joint_calib.train.training` — ``joint-calib train``; :mod:`joint_calib.train.evaluate` —
  ``joint-calib evaluate``; :mod:`joint_calib.train.predict` / :mod:`joint_calib.train.predictions`
  — ``joint-calib predict`` and its file format; :mod:`joint_calib.train.model_dir` — the model
  directory (written whole, checked whole; ``joint-calib info MODEL_DIR``).
* :mod:`joint_calib.train.streaming` — :class:`~joint_calib.train.streaming.JointEstimator`, the
  one-reading-at-a-time API a control loop imports; :mod:`joint_calib.train.export` — ONNX /
  TorchScript; :mod:`joint_calib.train.compat` — whether a model may read another rig's data.

Reads datasets only through :mod:`joint_calib.calibrate.dataset` and logs only through
:mod:`joint_calib.calibrate.readings`; imports no later stage and nothing from ``collect``.
"""

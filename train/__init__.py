"""Estimators: learn the joint's orientation from its magnetic readings.

* :mod:`joint_calib.train.models` — the MLP baseline, the paper's window LSTM and the Fusion DVBF
  (torch).
* :mod:`joint_calib.train.training` — ``joint-calib train``; :mod:`joint_calib.train.evaluate` —
  ``joint-calib evaluate``; :mod:`joint_calib.train.predict` / :mod:`joint_calib.train.predictions`
  — ``joint-calib predict`` and its file format.
* :mod:`joint_calib.train.streaming` — :class:`~joint_calib.train.streaming.JointEstimator`, the
  one-reading-at-a-time API a control loop imports; :mod:`joint_calib.train.export` — ONNX /
  TorchScript.

Reads datasets only through :func:`joint_calib.calibrate.dataset.load_dataset`; imports no later
stage.
"""

"""Estimators: learn the joint's orientation from its magnetic readings.

* :mod:`train.models` — the MLP baseline, the paper's window LSTM and the Fusion DVBF (torch).
* :mod:`train.training` — ``joint-calib train``; :mod:`train.evaluate` — ``joint-calib evaluate``;
  :mod:`train.predict` / :mod:`train.predictions` — ``joint-calib predict`` and its file format.
* :mod:`train.streaming` — :class:`~train.streaming.JointEstimator`, the one-reading-at-a-time API
  a control loop imports; :mod:`train.export` — ONNX / TorchScript.

Reads datasets only through :func:`calibrate.dataset.load_dataset`; imports no later stage.
"""

"""Offline stage: turn MCAP logs into calibrated, cleaned, split Parquet datasets.

* :mod:`joint_calib.calibrate.dataset` — the dataset format (writer and reader; the contract for
  train/viz).
* :mod:`joint_calib.calibrate.health` — per-stream health and per-sample flags (spikes, frozen
  runs, …).
* :mod:`joint_calib.calibrate.clock` — tracker ↔ magnetic clock offset from the data.
* :mod:`joint_calib.calibrate.mounting` — the two tracker mounting rotations and the robot's
  response lag.
* :mod:`joint_calib.calibrate.align` — ground truth at every magnetic sample, splits, the dataset.
"""

"""Offline stage: turn MCAP logs into calibrated, cleaned, split Parquet datasets.

* :mod:`joint_calib.calibrate.dataset` — the dataset format (writer and reader; the contract for
  train/viz).
* :mod:`joint_calib.calibrate.health` — per-stream health and per-sample flags (spikes, frozen
  runs, …).
* :mod:`joint_calib.calibrate.clock` — tracker ↔ magnetic clock offset from the data.
* :mod:`joint_calib.calibrate.mounting` — the two tracker mounting rotations and the robot's
  response lag.
* :mod:`joint_calib.calibrate.align` — ground truth at every magnetic sample, splits, the dataset;
  ``calibrate_files`` and ``align_files``, what the commands run.
* :mod:`joint_calib.calibrate.calibration` — ``calibration.json`` (writer and reader), its typed
  records in :mod:`~joint_calib.calibrate.calibration_model`; ``meta/info.json``'s in
  :mod:`~joint_calib.calibrate.dataset_info`; both migrate through
  :mod:`~joint_calib.calibrate.versions`.
* :mod:`joint_calib.calibrate.settings` — the sensors' facts and the ``[health]`` overrides that
  cleaning, health and readings share.
* :mod:`joint_calib.calibrate.summary` and :mod:`~joint_calib.calibrate.render` — what ``info``
  reports, and how the commands print their results.
"""

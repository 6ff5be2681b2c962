"""Offline stage: turn MCAP logs into calibrated, cleaned, split Parquet datasets.

* :mod:`calibrate.dataset` — the dataset format (writer and reader; the contract for train/viz).
* :mod:`calibrate.health` — per-stream health and per-sample flags (spikes, frozen runs, …).
* :mod:`calibrate.clock` — tracker ↔ magnetic clock offset from the data.
* :mod:`calibrate.mounting` — the two tracker mounting rotations and the robot's response lag.
* :mod:`calibrate.align` — ground truth at every magnetic sample, splits, the dataset.
"""

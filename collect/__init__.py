"""Stage 1, on the robot: drive the joint and record synchronised streams into one MCAP log.

* :mod:`joint_calib.collect.log_format` — the recording format (writer and reader; the one place
  it lives).
* :mod:`joint_calib.collect.devices` — the device layer: one small abstract class per kind of
  device.
* :mod:`joint_calib.collect.trajectory` — random-walk and coverage target generators.
* :mod:`joint_calib.collect.sim` — the physics-simulated rig (magpylib), the embedded default.
* :mod:`joint_calib.collect.recorder` — runs sources concurrently into one writer.
"""

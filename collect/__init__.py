"""Stage 1, on the robot: drive the joint and record synchronised streams into one MCAP log.

* :mod:`collect.log_format` — the recording format (writer and reader; the one place it lives).
* :mod:`collect.devices` — the device layer: one small abstract class per kind of device.
* :mod:`collect.trajectory` — random-walk and coverage target generators.
* :mod:`collect.sim` — the physics-simulated rig (magpylib), the embedded default.
* :mod:`collect.recorder` — runs sources concurrently into one writer.
"""

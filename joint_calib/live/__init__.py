"""``joint-calib estimate``: trained models on every joint's live readings, estimates published.

Where each piece lives, and why (data flows collect → calibrate → train; ``train`` imports
nothing from ``collect``):

* :mod:`joint_calib.train.live` — the per-joint loop (reading check → model → watchdog) and the
  session runner. It sees readings as plain values through an interface, so the loop is the
  same for the simulator, the I2C driver and rosbridge, and ``train`` stays free of devices.
* :mod:`joint_calib.calibrate.readings` — ``LiveReadingCheck``, the causal form of the offline
  cleaning, so a live reading is flagged by the rules the model's dataset was cleaned with.
* :mod:`joint_calib.collect.backends.rosbridge_live` — the shared MagneticSensor subscription
  (one for all joints, by id) and the JointState publisher: devices and links are collect's.
* :mod:`joint_calib.collect.sim.live` — the simulated joint on its random walk in real time.
* ``/estimate/<joint>`` — a channel of the log format (:mod:`joint_calib.collect.log_format`),
  so every reader of logs can read a session's estimates.
* this package, on the top floor beside the CLI — it wires a rig's sources into the loop, the
  loop into the publisher and the log, and is the only place that knows both sides.
"""

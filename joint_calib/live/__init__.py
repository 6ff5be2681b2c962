"""``joint-calib estimate``: trained models on every joint's live readings, estimates published.

The live estimate in one place, a layer above the stages: it may import ``collect``,
``calibrate``, ``train``, ``viz`` (the live viewer) and the shared floor, always through their
public names; only the top CLI (``joint_calib.cli``) and tests import it, and no stage does.

* :mod:`.cli` — the command: parses its options, calls :func:`.session.run_estimate`, renders.
* :mod:`.options` — :class:`~.options.Options`, the command line's settings as one record.
* :mod:`.plan` — the joints (rig + model) and where estimates go; the deployment file
  (``robot-estimate.toml``) and its typed model.
* :mod:`.session` — one session: every joint's model, source, publisher and log wired together.
* :mod:`.loop` — the per-joint loop (reading check → model → watchdog) and the session runner.
  It sees readings as plain values through an interface, so the loop is the same for the
  simulator, the I2C driver and rosbridge.
* :mod:`.sources` — collect's devices as the loop's reading sources; :mod:`.sim`, the simulated
  joint on its random walk in real time (a child process per joint); :mod:`.rosbridge`, the
  shared MagneticSensor subscription (one for all joints, by id) and the JointState publisher.
* :mod:`.publish`, :mod:`.record`, :mod:`.reference`, :mod:`.display`, :mod:`.report` — the
  estimates as ROS messages, the session log, live error against the trackers, the status
  lines, the summary.

From the stages: ``calibrate.readings.LiveReadingCheck`` (the causal form of the offline
cleaning, so a live reading is flagged by the rules the model's dataset was cleaned with),
``train.streaming.JointEstimator`` (the model, one reading at a time), collect's simulator,
device configs and rosbridge link. ``/estimate/<joint>`` is a channel of the log format
(:mod:`joint_calib.collect.log_format`), so every reader of logs can read a session's estimates.
"""

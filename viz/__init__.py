"""Review in Rerun: logs, datasets and predictions as one recording with a default layout.

* :mod:`joint_calib.viz.review` — :func:`build_review` and the sinks (:func:`save_review`, spawn,
  serve).
* :mod:`joint_calib.viz.log_view` — a collection log's streams as entities.
* :mod:`joint_calib.viz.dataset_view` — a dataset's rows, split and flags.
* :mod:`joint_calib.viz.predictions_view` — predictions, their error and a second ball.
* :mod:`joint_calib.viz.blueprint` — the default layout.
* :mod:`joint_calib.viz.geometry` — the ball, the magnets and the sensors.
* :mod:`joint_calib.viz.cli` — ``joint-calib viz``.

Everything time-varying goes through ``rr.send_columns`` (whole columns, never per-row calls).
"""

from .review import Review, build_review, save_review, serve_review, spawn_review

__all__ = ["Review", "build_review", "save_review", "serve_review", "spawn_review"]

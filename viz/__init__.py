"""Review in Rerun: logs, datasets and predictions as one recording with a default layout.

* :mod:`viz.review` — :func:`build_review` and the sinks (:func:`save_review`, spawn, serve).
* :mod:`viz.log_view` — a collection log's streams as entities.
* :mod:`viz.dataset_view` — a dataset's rows, split and flags.
* :mod:`viz.predictions_view` — predictions, their error and a second ball.
* :mod:`viz.blueprint` — the default layout.
* :mod:`viz.geometry` — the ball, the magnets and the sensors.
* :mod:`viz.cli` — ``joint-calib viz``.

Everything time-varying goes through ``rr.send_columns`` (whole columns, never per-row calls).
"""

from .review import Review, build_review, save_review, serve_review, spawn_review

__all__ = ["Review", "build_review", "save_review", "serve_review", "spawn_review"]

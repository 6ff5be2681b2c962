"""What a model family's ``fit`` records of itself in ``config.json``: typed, every key declared.

The torch loop's clipped steps, the physics family's geometry fit, a ``+physics`` family's prior,
``--search``'s trials. Below the families (which fill it) and the model directory's typed config
(which holds it), importing neither.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, SerializerFunctionWrapHandler, model_serializer

ArchValue = int | float | str | bool
"""An architecture value: each family names its keys and bounds them (``ModelFamily.arch``)."""


class Record(BaseModel):
    """A part of ``config.json``: every key declared, none unknown."""

    model_config = ConfigDict(extra="forbid")


class GeometryFit(Record):
    """The physics family's least-squares fit of the rig's geometry (what it found, how long)."""

    readings: int
    residual_std_mT: float | None
    nominal_residual_std_mT: float | None
    max_magnet_shift_mm: float | None
    max_sensor_shift_mm: float | None
    max_turn_deg: float | None
    strength_pct: list[float | None]
    max_gain_dev_pct: float | None
    max_offset_mT: float | None
    evaluations: int
    seconds: float
    message: str
    layout: str
    span_s: float | None
    noise: str


class PriorRecord(Record):
    """A ``+physics`` family: the prior alone on val, and whether the network was kept."""

    physics_val_geodesic_rmse_deg: float | None
    network_kept: bool
    geometry_fit: GeometryFit | None = None


class SearchSetting(Record):
    """One setting ``--search`` tried (``kl_weight`` for the families that use it)."""

    lr: float
    weight_decay: float
    batch_size: int
    input_noise: float
    kl_weight: float | None = None  # the families that use it (and only they write it)
    arch: dict[str, ArchValue]

    @model_serializer(mode="wrap")
    def _without_unused_kl_weight(self, handler: SerializerFunctionWrapHandler) -> object:
        out = handler(self)
        if self.kl_weight is None and isinstance(out, dict):
            out.pop("kl_weight", None)
        return out


class SearchTrial(SearchSetting):
    val_geodesic_rmse_deg: float | None


class SearchRecord(Record):
    trials: list[SearchTrial]
    best: SearchSetting
    final_val_geodesic_rmse_deg: float | None
    kept: Literal["final", "trial"]


FillMode = Literal["auto", "on", "off"]


class FillRecord(Record):
    """The torch families' coverage fill (:mod:`joint_calib.train.fill`): whether it ran, why
    not, and what it learned from the split."""

    mode: FillMode
    used: bool
    reason: str = ""
    physics_val_rmse_deg: float | None = None
    knn_val_rmse_deg: float | None = None
    reach_deg: float | None = None
    nearest_deg: float | None = None
    windows: int = 0
    window_rows: int = 0

    def line(self) -> str:
        """One line for ``train``'s progress and ``info``."""
        if not self.used:
            return f"physics fill off: {self.reason}"
        knn = f" against kNN's {self.knn_val_rmse_deg:.3g}°" if self.knn_val_rmse_deg else ""
        what = (
            f"{self.windows} readings"
            if self.window_rows == 1
            else f"{self.windows} windows of {self.window_rows} readings"
        )
        return (
            f"physics fill: {what} at poses "
            f"{self.nearest_deg or 0:.2g}–{self.reach_deg or 0:.3g}° beyond the train poses (the "
            "val poses' median and farthest distance from them), from the physics model fitted to "
            f"the train split (val {self.physics_val_rmse_deg or 0:.3g}°{knn})"
        )


class FitRecord(Record):
    """What a family's ``fit`` adds to ``config.json`` (None where a family has no such thing)."""

    train_seconds: float | None = None  # None: ``train`` measures it around ``fit``
    clipped_steps: int | None = None  # torch families: steps the relative clip shortened
    geometry_fit: GeometryFit | None = None  # physics
    prior: PriorRecord | None = None  # the +physics families
    search: SearchRecord | None = None  # --search
    coverage_fill: FillRecord | None = None  # the torch families

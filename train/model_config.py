"""The typed model of a model directory's ``config.json`` (written and read by
:mod:`joint_calib.train.model_dir`, its one owner).

Every key is declared (``extra="forbid"``: an unknown key is refused, naming it); the family's
own records (the torch loop's clipped steps, the physics fit, the prior, the search) are typed
sub-models that are None for a family without them. The architecture is a map of scalars whose
keys and bounds the family checks (:meth:`~joint_calib.train.family.ModelFamily.arch`).
"""

from __future__ import annotations

from typing import Any, Final, Literal

import numpy as np
from pydantic import Field

from .data import Normalisation
from .fit_records import ArchValue, FitRecord, Record
from .settings import TrainSettings

FORMAT_NAME: Final = "joint-calib-model"
FORMAT_VERSION: Final = "3"
MAX_SENSORS = 64


MIN_NORM_STD = 1e-6  # the smallest plausible spread of a normalised input or output
MAX_NORM = 1e6  # the largest plausible mean or spread (mT, rad)


class SplitRows(Record):
    """One split's rows: their count and the sha256 of their sorted row ids."""

    rows: int
    sha256: str


class TrainedRows(Record):
    train: SplitRows
    val: SplitRows


class JointName(Record):
    name: str | None = None
    id: int | str | None = None


class TrainedJoint(JointName):
    """The dataset's joint entry, with its Euler convention."""

    euler: str | None = None


class RigIdentity(Record):
    """What :func:`~joint_calib.train.compat.rig_identity` records of the rig trained on."""

    joint: JointName = Field(default_factory=JointName)
    euler: str | None = None
    sensor_ids: list[int | str] | None = None
    magnet_layout: str | None = None


class DatasetRef(Record):
    path: str | None = None
    fingerprint: str | None = None
    rows: dict[str, int] | None = None  # row count per split, as the dataset's info holds it
    # the frame of the ground truth it trained on ("joint", or a tracker's: the model then
    # predicts a tracker's orientation, not joint angles); None: trained before frames were
    # stated, its ground truth taken as the joint's
    ground_truth_frame: str | None = None
    # what cleaning learned from its readings (steps, noise, frozen runs, dead sensors and axes,
    # calibrate's SensorFigures.to_dict): the live check flags readings by the same figures, so a
    # sensor or axis that was dead in training is missing live too; None: written before them
    sensor_figures: dict[str, Any] | None = None


class InputContract(Record):
    field: str
    ok: str
    control: str


class NormalisationValues(Record):
    """The train split's centring and scaling (checked against ``sensor_count`` on reading)."""

    mag_mean: list[list[float]]
    mag_std: list[list[float]]
    target_mean: list[float]
    target_std: list[float]

    def arrays(self) -> Normalisation:
        return Normalisation(
            mag_mean=np.asarray(self.mag_mean, dtype=np.float64),
            mag_std=np.asarray(self.mag_std, dtype=np.float64),
            target_mean=np.asarray(self.target_mean, dtype=np.float64),
            target_std=np.asarray(self.target_std, dtype=np.float64),
        )

    def check(self, sensor_count: int) -> None:
        """Raises ValueError naming the first array of the wrong shape, not finite, or std ≤ 0."""
        shapes = {
            "mag_mean": (sensor_count, 3),
            "mag_std": (sensor_count, 3),
            "target_mean": (3,),
            "target_std": (3,),
        }
        for key, shape in shapes.items():
            try:
                a = np.asarray(getattr(self, key), dtype=np.float64)
            except ValueError:  # ragged lists
                a = np.zeros(0)
            if (
                a.shape != shape
                or not np.isfinite(a).all()
                or key.endswith("std")
                and (a <= 0).any()
            ):
                above = " above 0" if key.endswith("std") else ""
                raise ValueError(f"normalisation.{key} is not {shape} finite numbers{above}")
            # fields in mT and angles in rad: a spread below 1e-6 (far under any sensor's
            # resolution) or a value past 1e6 is a damaged file, and would turn every
            # prediction into garbage (x / 1e-300 = inf) without an error
            bad = (np.abs(a) > MAX_NORM) | ((a < MIN_NORM_STD) if key.endswith("std") else False)
            if bad.any():
                raise ValueError(
                    f"normalisation.{key}: {int(bad.sum())} of {a.size} values outside "
                    f"[{MIN_NORM_STD:g}, {MAX_NORM:g}] (e.g. {a[bad].flat[0]:.3g}); not a "
                    "trained model's, re-train"
                )


class Created(Record):
    utc: str
    user: str
    host: str
    command: str


class TrainingRecord(FitRecord):
    """What ``train`` knows of a run: the inputs, the rows, the settings, how it ended."""

    sensor_count: int  # 1..MAX_SENSORS, checked by the reader
    normalisation: NormalisationValues
    euler: str
    joint: TrainedJoint
    rig: RigIdentity
    needs_targets: bool
    has_uncertainty: bool
    inputs: InputContract
    output: str
    dataset: DatasetRef
    trained_rows: TrainedRows | None = None  # None: written before row fingerprints
    training: TrainSettings
    train_seconds: float
    best_epoch: int
    best_val_geodesic_rmse_deg: float | None
    stop_reason: str
    # Ctrl-C ended the run: the best epoch so far, not a finished training (train --keep-partial,
    # or no model there before); False in models written before the flag
    interrupted: bool = False


class ModelConfig(TrainingRecord):
    """``config.json`` of format :data:`FORMAT_VERSION` (older formats are brought to it by
    :func:`joint_calib.train.model_dir.migrate` before this model reads them)."""

    format: Literal["joint-calib-model"] = FORMAT_NAME
    format_version: Literal["3"] = FORMAT_VERSION
    migrated_from: str | None = None  # the version it was written in, when older
    model: str
    architecture: dict[str, ArchValue]
    window: int
    software_version: str
    created: Created
    weights_sha256: str
    files: dict[str, str]
    config_sha256: str

    @property
    def dataset_fingerprint(self) -> str | None:
        return self.dataset.fingerprint

    def trained_row_count(self, split: str) -> int | None:
        """Rows of ``split`` ("train" or "val") the model trained or selected on, if recorded."""
        if self.trained_rows is None:
            return None
        return int(getattr(self.trained_rows, split).rows)

    def norm(self) -> Normalisation:
        """The normalisation as arrays (checked against ``sensor_count`` when read)."""
        return self.normalisation.arrays()

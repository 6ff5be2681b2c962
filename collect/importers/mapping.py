"""The import mapping: a small TOML file that says what a foreign log's columns or topics mean.

Every section is optional; what a mapping leaves out, the importer detects (and says what it
chose). The mapping that was finally used, detected parts filled in, is stored in the imported
log's ``import`` metadata, so the same file can be passed back with ``--map``.

Example for a text log (all keys shown; units in comments)::

    [text]
    delimiter = "auto"          # "auto" | "whitespace" | "," | ";" | "\\t"
    comment = "#"
    header = true               # false: columns are named by 0-based position, "0", "1", …
    skip_rows = 0               # lines before the header (or before the data)
    tracker_rows = "auto"       # true: rows changing only the ground truth are tracker updates

    [time]
    column = "ticks"            # leave out: no time column, samples spaced at rate_hz
    unit = "ticks"              # s | ms | us | ns | ticks
    rate_hz = 1000.0            # ticks per second, or the sample rate when there is no column
    wrap = 65536                # "auto" | "none" | the counter's modulus
    start = "2024-03-01T12:00:00+00:00"  # origin of relative times (default: file mtime − duration)

    [[sensors]]                 # one table per sensor, in order
    id = 0
    x = "mx0"
    y = "my0"
    z = "mz0"
    unit = "mT"                 # mT | T | uT | G | LSB
    lsb_mT = 0.13               # unit = "LSB" only (default: the rig's magnetic.lsb_mT)
    negate_z = false            # raw TLE493D z points the other way (the firmware negates it)

    [ground_truth]              # stored on /joint/orientation
    kind = "quaternion"         # or "euler"
    columns = ["qx", "qy", "qz", "qw"]
    order = "xyzw"              # component order of `columns` (quaternion): "xyzw" | "wxyz"
    convention = "xyz"          # scipy Euler sequence (euler; default: the rig's joint.euler)
    unit = "rad"                # rad | deg (euler)

    [targets]
    columns = ["target_q0", "target_q1", "target_q2"]
    unit = "rad"

    [truth]
    frame = "tracker-relative"  # the ground truth's frame (default: decided from the data):
                                # "joint" (already the joint's orientation), "tracker-world"
                                # (one tracker's absolute pose), "tracker-relative" (a moving
                                # tracker in a base tracker's frame)
    interleaved = "auto"        # true: rows alternate between a moving and a static tracker
                                # in one pose column group (told apart by their poses)

and for a ROS bag::

    [bag]
    joint_id = 0
    magnetic_topic = "/roboy/middleware/MagneticSensor"
    target_topic = "/joint_targets"            # sensor_msgs/JointState
    target_names = ["shoulder_left_axis0", "shoulder_left_axis1", "shoulder_left_axis2"]
    ground_truth_topic = "/joint_states_training"   # JointState or PoseStamped, already the joint
    ground_truth_names = ["shoulder_left_axis0", "shoulder_left_axis1", "shoulder_left_axis2"]
    ground_truth_convention = "xyz"   # Euler sequence of those angles (default: the rig's)
    base = "tracker_base"        # a PoseStamped/TransformStamped topic or a tf child frame
    moving = "tracker_arm"
    header_stamps = true         # publish_time from header.stamp (false: the bag's receive time)
"""

from __future__ import annotations

import tomllib
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from joint_calib.errors import UserError, validation_line
from joint_calib.rotations import check_euler_sequence

TimeUnit = Literal["s", "ms", "us", "ns", "ticks"]
FieldUnit = Literal["mT", "T", "uT", "G", "LSB"]
AngleUnit = Literal["rad", "deg"]

# mT per unit (LSB comes from the sensor's sensitivity instead).
FIELD_UNIT_MT: dict[str, float] = {"mT": 1.0, "T": 1000.0, "uT": 1e-3, "G": 0.1}
# ns per unit.
TIME_UNIT_NS: dict[str, float] = {"s": 1e9, "ms": 1e6, "us": 1e3, "ns": 1.0}


class MappingError(UserError):
    """The mapping file is invalid, or names something the source lacks."""


class _Model(BaseModel):
    # A key the model does not know is a typo until proven otherwise.
    model_config = ConfigDict(extra="forbid")


class TextMap(_Model):
    delimiter: str = Field(
        default="auto", description='"auto", "whitespace", or the separator character'
    )
    comment: str = Field(default="#", max_length=1)
    header: bool = True
    skip_rows: int = Field(default=0, ge=0)
    tracker_rows: bool | Literal["auto"] = Field(
        default="auto",
        description="rows that change only the ground truth are tracker updates, not readings",
    )

    @field_validator("delimiter")
    @classmethod
    def _delimiter(cls, v: str) -> str:
        if v not in ("auto", "whitespace") and len(v) != 1:
            raise ValueError(f'expected "auto", "whitespace" or one character, got {v!r}')
        return v


class TimeMap(_Model):
    column: str | None = None
    unit: TimeUnit | None = Field(
        default=None, description="default: guessed from the name or the spacing"
    )
    rate_hz: Annotated[float, Field(gt=0)] | None = None
    wrap: int | Literal["auto", "none"] = "auto"
    start: str | int | None = Field(
        default=None, description="ISO 8601 time or ns since the Unix epoch"
    )

    @field_validator("wrap")
    @classmethod
    def _wrap(cls, v: int | str) -> int | str:
        if isinstance(v, int) and v < 2:
            raise ValueError(f"a counter modulus must be >= 2, got {v}")
        return v


class SensorMap(_Model):
    id: int | None = Field(default=None, ge=0, le=255)
    x: str
    y: str
    z: str
    unit: FieldUnit = "mT"
    lsb_mT: Annotated[float, Field(gt=0)] | None = None
    negate_z: bool = False


class GroundTruthMap(_Model):
    kind: Literal["quaternion", "euler"]
    columns: list[str]
    order: Literal["xyzw", "wxyz"] = "xyzw"
    convention: str | None = None
    unit: AngleUnit = "rad"

    @field_validator("convention")
    @classmethod
    def _seq(cls, v: str | None) -> str | None:
        return None if v is None else check_euler_sequence(v)

    @model_validator(mode="after")
    def _count(self) -> GroundTruthMap:
        want = 4 if self.kind == "quaternion" else 3
        if len(self.columns) != want:
            raise ValueError(
                f"{self.kind} ground truth needs {want} columns, got {len(self.columns)}"
            )
        return self


TruthFrame = Literal["joint", "tracker-world", "tracker-relative"]
"""Which frame a log's ground truth is in: the joint's own (socket → ball), or a tracker's pose
with the two mounting rotations still in it (world or base tracker → moving tracker)."""
TRUTH_FRAMES: tuple[TruthFrame, ...] = typing.get_args(TruthFrame)


class TruthMap(_Model):
    frame: TruthFrame | None = Field(
        default=None, description="the ground truth's frame; default: decided from the data"
    )
    interleaved: bool | Literal["auto"] = Field(
        default="auto",
        description="the pose columns alternate between a moving and a static tracker",
    )


class TargetsMap(_Model):
    columns: list[str] = Field(min_length=3, max_length=3)
    unit: AngleUnit = "rad"


class BagMap(_Model):
    joint_id: int | None = Field(default=None, ge=0, le=255)
    magnetic_topic: str | None = None
    target_topic: str | None = None
    target_names: list[str] | None = Field(default=None, min_length=3, max_length=3)
    ground_truth_topic: str | None = None
    ground_truth_names: list[str] | None = Field(default=None, min_length=3, max_length=3)
    ground_truth_unit: AngleUnit = "rad"
    ground_truth_convention: str | None = Field(
        default=None, description="Euler sequence of a JointState ground truth; default: the rig's"
    )
    base: str | None = None
    moving: str | None = None
    header_stamps: bool = True
    max_pair_gap_s: Annotated[float, Field(gt=0)] = Field(
        default=0.05, description="base and moving poses further apart than this are not paired"
    )

    @field_validator("ground_truth_convention")
    @classmethod
    def _seq(cls, v: str | None) -> str | None:
        return None if v is None else check_euler_sequence(v)


class Mapping(_Model):
    """A whole mapping file. Sections left out are detected from the source."""

    text: TextMap = Field(default_factory=TextMap)
    time: TimeMap = Field(default_factory=TimeMap)
    sensors: list[SensorMap] | None = Field(default=None, min_length=1, max_length=256)
    ground_truth: GroundTruthMap | None = None
    targets: TargetsMap | None = None
    truth: TruthMap | None = None
    bag: BagMap = Field(default_factory=BagMap)

    def to_toml(self) -> str:
        """TOML text of this mapping (defaults filled in), loadable with :func:`load_mapping`."""
        import tomli_w

        return tomli_w.dumps(self.model_dump(mode="json", exclude_none=True))

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude_none=True)


# ---- loading, with one-line errors ------------------------------------------------------------


def _model_at(loc: tuple[Any, ...]) -> type[BaseModel] | None:
    """The model class that holds the key at ``loc[-1]`` (to list the keys it allows)."""
    model: Any = Mapping
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        field = (
            model.model_fields.get(part)
            if isinstance(model, type) and issubclass(model, BaseModel)
            else None
        )
        if field is None:
            return None
        model = _inner_model(field.annotation)
        if model is None:
            return None
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def _inner_model(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _inner_model(arg)
        if found is not None:
            return found
    return None


def _unknown_key(loc: tuple[Any, ...]) -> str:
    model = _model_at(loc)
    allowed = (
        ", ".join(model.model_fields) if model is not None else "see joint-calib import --help"
    )
    return f"unknown key; expected one of: {allowed}"


def _one_line(err: ValidationError) -> str:
    return validation_line(err, unknown_key=_unknown_key)


def mapping_from_dict(data: dict[str, Any], *, source: str | Path = "<mapping>") -> Mapping:
    """Validate a mapping given as a dict; errors become one :class:`MappingError` line."""
    try:
        return Mapping.model_validate(data)
    except ValidationError as err:
        raise MappingError(_one_line(err), path=source) from None


def load_mapping(path: str | Path | None) -> Mapping:
    """Load a mapping file; ``None`` gives the empty mapping (detect everything)."""
    if path is None:
        return Mapping()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MappingError(
            "no such mapping file; pass an existing TOML file or omit --map", path=path
        ) from None
    except OSError as exc:
        raise MappingError(f"cannot read mapping file ({exc.strerror})", path=path) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MappingError(f"not valid TOML: {exc}", path=path) from None
    return mapping_from_dict(data, source=path)

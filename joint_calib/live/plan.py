"""What an estimate session runs: joints (rig + model), where estimates go, how long to wait.

From the command line (``--rig FILE --model DIR``, repeated in pairs) or from a small deployment
file naming every joint of the robot::

    # robot-estimate.toml
    version = 1                          # optional; the format version
    watchdog_s = 0.2                     # optional; default 10 nominal reading periods

    [publish]
    rosbridge = "robot.local:9090"       # optional; default the rigs' [magnetic.rosbridge]
    topics = { lstm = "/roboy/pinky/sensing/lstm_joint_states" }   # per model kind (optional)

    [[joint]]
    rig = "rigs/shoulder_left.toml"      # paths relative to this file
    model = "models/shoulder_left_lstm"
    calibration = "cal/shoulder_left.json"   # optional: live error against its trackers

    [[joint]]
    rig = "rigs/head.toml"
    model = "models/head_lstm"
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from joint_calib.errors import UserError, validation_line
from joint_calib.files import load_toml
from joint_calib.rig import Rig, load_rig

DEFAULT_TOPICS = {
    "lstm": "/roboy/pinky/sensing/lstm_joint_states",
    "dvbf": "/roboy/pinky/sensing/dvbf_joint_states",
    "physics": "/external_joint_states",
}
"""The robot's own topics (Roboy's estimator node publishes its LSTM and DVBF joint states on the
first two, its physics-based estimator on the third); other kinds get
``/roboy/pinky/sensing/<kind>_joint_states``."""
STATUS_SUFFIX = "/status"
"""Beside each JointState topic, a ``diagnostic_msgs/DiagnosticArray`` per estimate on
``<topic>/status``: its status, uncertainty and flagged sensors."""


def default_topic(kind: str) -> str:
    return DEFAULT_TOPICS.get(kind, f"/roboy/pinky/sensing/{kind}_joint_states")


@dataclass
class JointPlan:
    """One joint of the session."""

    rig: Rig
    rig_path: Path | None  # None: the default simulated rig
    model_dir: Path
    watchdog_s: float | None = None
    calibration: Path | None = None  # maps this joint's trackers to the joint (live error)


@dataclass
class Plan:
    joints: list[JointPlan]
    rosbridge: str | None = None  # "host:port" for the publisher
    topics: dict[str, str] = field(default_factory=dict)  # kind -> topic overrides
    watchdog_s: float | None = None
    source: str = "command line"


DEPLOYMENT_VERSION = 1
"""The deployment file's format version (``version = 1``; a file without one is of version 1)."""


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class DeploymentJoint(_Table):
    """A ``[[joint]]`` table: paths relative to the deployment file."""

    rig: str | None = Field(
        default=None, description="rig file; default the simulated left shoulder"
    )
    model: str = Field(min_length=1, description="model directory (joint-calib train)")
    watchdog_s: float | None = Field(default=None, gt=0, le=60)
    calibration: str | None = Field(default=None, description="calibration.json of this joint")


class DeploymentPublish(_Table):
    """The ``[publish]`` table."""

    rosbridge: str | None = Field(default=None, min_length=1)
    topics: dict[str, str] = Field(default_factory=dict)


class Deployment(_Table):
    """The deployment file (``robot-estimate.toml``), as written."""

    version: int = Field(default=DEPLOYMENT_VERSION, strict=True, description="format version")
    watchdog_s: float | None = Field(default=None, gt=0, le=60)
    publish: DeploymentPublish = Field(default_factory=DeploymentPublish)
    joint: list[DeploymentJoint] = Field(min_length=1)

    @field_validator("version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != DEPLOYMENT_VERSION:
            raise ValueError(
                f"{v} is not a version this joint-calib reads ({DEPLOYMENT_VERSION}); "
                "upgrade joint-calib"
            )
        return v


def read_deployment(path: str | Path) -> Deployment:
    """The deployment file as written; a bad one is one line naming the file and the key."""
    path = Path(path)
    data = load_toml(path, what="deployment file")
    try:
        return Deployment.model_validate(data)
    except ValidationError as err:
        line = validation_line(
            err,
            unknown_key=lambda loc: (
                "unknown key; expected version, watchdog_s, [publish] (rosbridge, topics) and "
                "[[joint]] tables with rig, model, watchdog_s, calibration"
            ),
        )
        raise UserError(line, path=path) from None


def load_deployment(path: str | Path) -> Plan:
    """Read and check a deployment file, its rigs loaded; paths in it are relative to the file."""
    path = Path(path)
    dep = read_deployment(path)
    base = path.parent
    joints = []
    for j in dep.joint:
        rig_path = (base / j.rig) if j.rig is not None else None
        cal = base / j.calibration if j.calibration is not None else None
        joints.append(JointPlan(load_rig(rig_path), rig_path, base / j.model, j.watchdog_s, cal))
    plan = Plan(
        joints,
        dep.publish.rosbridge,
        dict(dep.publish.topics),
        dep.watchdog_s,
        source=str(path),
    )
    check_plan(plan)
    return plan


def plan_from_options(rigs: tuple[str, ...], models: tuple[str, ...]) -> Plan:
    """``--rig``/``--model`` pairs in order; one ``--model`` alone runs on the default rig."""
    if not models:
        raise UserError(
            "--model: give a model directory (joint-calib train), e.g. --model demo/lstm, "
            "or a deployment file with --deploy"
        )
    if rigs and len(rigs) != len(models):
        raise UserError(
            f"got {len(rigs)} --rig and {len(models)} --model; give them in pairs, one --rig "
            "before each --model (or one --model alone for the default simulated rig)"
        )
    if not rigs and len(models) > 1:
        raise UserError(
            "several --model need a --rig each (one joint per rig); pair them as "
            "--rig A.toml --model A --rig B.toml --model B"
        )
    pairs = zip(rigs, models, strict=True) if rigs else [(None, models[0])]
    joints = [JointPlan(load_rig(r), Path(r) if r is not None else None, Path(m)) for r, m in pairs]
    plan = Plan(joints)
    check_plan(plan)
    return plan


def check_plan(plan: Plan) -> None:
    """Joints must be told apart: by name (their log channels and joint names) and by id."""
    names: dict[str, str] = {}
    for j in plan.joints:
        name = j.rig.joint.name
        where = str(j.rig_path or "the default rig")
        if name in names:
            raise UserError(
                f"joint {name!r} appears twice ({names[name]} and {where}); each joint once, "
                "with its own rig"
            )
        names[name] = where
    joint_names: dict[str, str] = {}
    for j in plan.joints:
        for n in j.rig.robot.joint_names:
            if n in joint_names:
                raise UserError(
                    f"robot.joint_names {n!r} is used by {joint_names[n]} and "
                    f"{j.rig.joint.name}; estimates would be indistinguishable on the topic"
                )
            joint_names[n] = j.rig.joint.name
    for kind, topic in plan.topics.items():
        if not topic.startswith("/"):
            raise UserError(f"topic for {kind!r}: {topic!r} must start with '/'")


def parse_topics(options: tuple[str, ...]) -> dict[str, str]:
    """``--topic [KIND=]TOPIC`` values: a kind's topic, or (without a kind) every kind's."""
    out: dict[str, str] = {}
    for opt in options:
        kind, sep, topic = opt.partition("=")
        if not sep:
            kind, topic = "*", opt
        if not topic.startswith("/"):
            raise UserError(
                f"--topic {opt!r}: expected [KIND=]/topic/name, e.g. "
                "--topic lstm=/roboy/pinky/sensing/lstm_joint_states"
            )
        out[kind] = topic
    return out


def parse_rosbridge(text: str, *, option: str = "--rosbridge") -> tuple[str, int]:
    """``HOST[:PORT]`` (or ``ws://HOST:PORT``) → (host, port); port 9090 by default."""
    t = text.removeprefix("ws://").rstrip("/")
    host, sep, port = t.rpartition(":")
    if not sep:
        host, port = t, "9090"
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"{option} {text!r}: expected HOST[:PORT], e.g. robot.local:9090")
    return host, int(port)

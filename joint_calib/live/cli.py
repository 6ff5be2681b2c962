"""``joint-calib estimate``: every joint's trained model on its live readings, estimates out."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import click

from joint_calib.errors import UserError
from joint_calib.options import output_option

from .options import Options
from .plan import Plan, load_deployment, parse_rosbridge, parse_topics


@click.command("estimate")
@click.option(
    "--rig",
    "rigs",
    multiple=True,
    type=click.Path(path_type=str),
    help="A joint's rig file; repeat with a --model after each (default: the simulated shoulder).",
)
@click.option(
    "--model",
    "models",
    multiple=True,
    type=click.Path(path_type=str),
    help="The model directory (joint-calib train) for the --rig before it.",
)
@click.option(
    "--deploy",
    type=click.Path(path_type=Path),
    default=None,
    help="A deployment TOML naming every joint (rig, model) instead of --rig/--model.",
)
@output_option(
    "Record the session: inputs, estimates, events (one log per joint when several).",
)
@click.option("--force", is_flag=True, help="Overwrite an existing -o log.")
@click.option(
    "--duration", type=float, default=None, help="Stop after S seconds (default: until Ctrl-C)."
)
@click.option("--seed", type=int, default=0, show_default=True, help="Simulated rigs: the seed.")
@click.option(
    "--watchdog-s",
    type=float,
    default=None,
    help="Invalid after this long without usable readings (default: 10 reading periods).",
)
@click.option("--no-publish", is_flag=True, help="Publish nothing (review, tests, recording).")
@click.option(
    "--rosbridge",
    default=None,
    help="HOST[:PORT] to publish to (default: the rigs' rosbridge; none for a simulated rig).",
)
@click.option(
    "--topic",
    "topics",
    multiple=True,
    help="[KIND=]TOPIC: where a model kind's estimates go (default: the robot's topics).",
)
@click.option(
    "--trackers/--no-trackers",
    default=None,
    help="Read and record the rig's trackers (default: on for simulated rigs, off for hardware).",
)
@click.option(
    "--report", is_flag=True, help="At the end: accuracy (needs -o for trackers), latency, faults."
)
@click.option(
    "--calibration",
    type=click.Path(path_type=Path),
    default=None,
    help="The joint's calibration (joint-calib calibrate): live error against its trackers.",
)
@click.option(
    "--frame",
    type=click.Choice(["joint", "tracker"]),
    default="joint",
    show_default=True,
    help="tracker: publish a model trained on ground truth left in a tracker's frame (its "
    "positions are then a tracker's orientation, not the joint's angles).",
)
@click.option(
    "--thread-per-joint",
    is_flag=True,
    help="Estimate each rosbridge joint on its own thread (default: the joints of one "
    "subscription on one thread, those with a reading pending in one batched update).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the session's summary as JSON.")
@click.option("--quiet", is_flag=True, help="No live status lines (warnings still show).")
@click.option("--serve", is_flag=True, help="Stream to a Rerun web viewer as it runs.")
@click.option("--spawn", is_flag=True, help="Stream to a native Rerun viewer (needs a display).")
@click.option("--host", default=None, help="--serve: host name in the printed URL.")
@click.option("--grpc-port", default=9876, show_default=True, help="--serve/--spawn: data port.")
@click.option("--web-port", default=9877, show_default=True, help="--serve: web viewer port.")
def estimate(
    rigs: tuple[str, ...],
    models: tuple[str, ...],
    deploy: Path | None,
    calibration: Path | None,
    **flags: Any,
) -> None:
    """Estimate every joint's orientation live and publish it as sensor_msgs/JointState.

    One process serves every joint: each rig's magnetic readings (sim, tle493d-i2c or
    rosbridge, where one MagneticSensor subscription serves all joints by id) go one at a time
    through that joint's model. Each estimate is published over rosbridge on the model kind's
    topic (the robot's by default: /roboy/pinky/sensing/lstm_joint_states,
    …/dvbf_joint_states, /external_joint_states), named by the rig's robot.joint_names, with the
    reading's sample time as its stamp, and a diagnostic_msgs/DiagnosticArray on TOPIC/status
    with its status and uncertainty. A joint without usable readings for the watchdog time is
    published as invalid (empty position), never with its last value.

    \b
    Examples:
      joint-calib estimate --model demo/lstm                        # the simulated joint
      joint-calib estimate --model demo/lstm --duration 15 --force -o demo/live.mcap --report
      joint-calib estimate --rig joint_calib/rigs/robot-shoulder-left-rosbridge.toml \\
          --model MODEL_DIR                                          # on the robot
      joint-calib estimate --deploy ROBOT-ESTIMATE.toml -o LIVE.mcap  # every joint
    """
    opts = command_options(**flags)
    plan = command_plan(rigs, models, deploy, calibration)
    from .session import run_estimate

    summary = run_estimate(plan, opts)
    if opts.as_json:
        click.echo(json.dumps(summary, indent=2, default=_json_default, allow_nan=False))
    else:
        from .report import summary_text

        click.echo(summary_text(summary))


def command_options(
    *,
    out: Path | None,
    force: bool,
    duration: float | None,
    seed: int,
    watchdog_s: float | None,
    no_publish: bool,
    rosbridge: str | None,
    topics: tuple[str, ...],
    trackers: bool | None,
    report: bool,
    as_json: bool,
    quiet: bool,
    serve: bool,
    spawn: bool,
    host: str | None,
    grpc_port: int,
    web_port: int,
    frame: str = "joint",
    thread_per_joint: bool = False,
) -> Options:
    """The command line's flags, checked, as the session's :class:`Options`."""
    _check_flags(serve, spawn, no_publish, rosbridge, duration, watchdog_s)
    return Options(
        out=out,
        force=force,
        duration_s=duration,
        seed=seed,
        watchdog_s=watchdog_s,
        publish=not no_publish,
        rosbridge=rosbridge,
        topics=parse_topics(topics),
        trackers=trackers,
        report=report,
        as_json=as_json,
        quiet=quiet or as_json,
        viewer="serve" if serve else "spawn" if spawn else None,
        host=host,
        grpc_port=grpc_port,
        web_port=web_port,
        frame=frame,
        together=not thread_per_joint,
    )


def _check_flags(
    serve: bool,
    spawn: bool,
    no_publish: bool,
    rosbridge: str | None,
    duration: float | None,
    watchdog_s: float | None,
) -> None:
    if serve and spawn:
        raise click.UsageError("choose one of --serve, --spawn")
    if no_publish and rosbridge:
        raise click.UsageError("--no-publish and --rosbridge contradict each other")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise UserError(f"--duration {duration}: expected a positive number of seconds")
    if watchdog_s is not None and not (math.isfinite(watchdog_s) and 0 < watchdog_s <= 60):
        raise UserError(f"--watchdog-s {watchdog_s}: expected seconds in (0, 60]")
    if rosbridge is not None:
        parse_rosbridge(rosbridge)


def command_plan(
    rigs: tuple[str, ...], models: tuple[str, ...], deploy: Path | None, calibration: Path | None
) -> Plan:
    """The joints: from ``--deploy``, else from the ``--rig``/``--model`` pairs."""
    if deploy is not None:
        if rigs or models:
            raise click.UsageError("give the joints either with --deploy or with --rig/--model")
        plan = load_deployment(deploy)
    else:
        from .plan import plan_from_options

        plan = plan_from_options(rigs, models)
    if calibration is not None:
        if len(plan.joints) > 1:
            raise click.UsageError(
                "--calibration is one joint's; with several joints name each one's in --deploy"
            )
        plan.joints[0].calibration = calibration
    return plan


def _json_default(obj: Any) -> Any:
    from joint_calib.files import json_default

    return json_default(obj)

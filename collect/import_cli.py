"""``joint-calib import``: bring a ROS bag or a text/CSV log in as a joint-calib log."""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

import click

from joint_calib.options import output_option, rig_option

from .render import messages_line, wrote_line

IMPORT_HELP = inspect.cleandoc(
    """Import a ROS bag or a text/CSV log into a joint-calib log (MCAP).

    SOURCE is a ROS 1 .bag, a ROS 2 bag (its directory with metadata.yaml; sqlite3 or MCAP
    storage) or a text log. No ROS installation is needed; message definitions the bag carries
    are used as they are.

    \b
    From a bag: the robot's MagneticSensor messages of one joint -> /magnetic (header stamp =
    publish time, bag receive time = log time); sensor_msgs/JointState -> /target (a command-like
    topic name) or ground truth (a tracker-derived joint state); PoseStamped / TransformStamped / tf
    tracker poses -> /tracker/base and /tracker/moving.
    From a text log: the robot's header styles are recognised without a mapping,
      time q.x q.y q.z q.w x y z magnet.x magnet.y magnet.z ...
      qx qy qz qw mx0 my0 mz0 mx1 my1 mz1 ...
    as are most others (time/t_ms/%time/ticks columns, mx0 / m0x / mag_s0_x / field.x0 sensor
    axes, quaternion and Euler ground truth, target_q0..2).

    \b
    Each guess is said on a "note:" line and kept in the log's import metadata:
      - a wrapping time counter is unwrapped with the modulus (powers of two and of ten, e.g.
        10^9 for ROS's nanosecond field) that makes the steps across its wraps look like the
        others; a jump back that is no wrap is a restart;
      - rows that change only the ground truth while the magnetic values repeat the row before
        are tracker updates, not readings (the robot's rviz plugin wrote a row per update);
      - a header glued to the first data row is split off; rows with more whole x/y/z groups
        than the header are more sensors; any other column count mismatch is an error;
      - a few damaged rows are skipped; readings sharing one time are counted;
      - ground truth from the readings' own rows marks the log's clock offset as known (zero).
    The README lists every heuristic with what it assumes and the mapping key that overrides it.

    Ground truth that is already the joint's orientation goes to /joint/orientation, and align
    then uses it directly (no mounting calibration). The log records the source's name, sha256
    and the mapping used (detected parts filled in) in its "import" metadata record; that
    mapping (key mapping_toml, also attached as mapping.toml) can be passed back with --map.

    \b
    Examples:
      joint-calib import recordings/legacy-rviz.log -o LEGACY.mcap   # the robot's text log
      joint-calib import SHOULDER.bag -o SHOULDER.mcap --joint-id 0  # ROS 1 bag
      joint-calib import ROSBAG2_DIR/ -o SESSION.mcap --rig MY-ROBOT.toml   # ROS 2 bag
      joint-calib import SENSORS.csv --map SENSORS-MAP.toml -o SENSORS.mcap

    \b
    A mapping file (every section and key optional):
      [text]
      delimiter = "auto"    # "auto" | "whitespace" | "," | ";" | "\\t"
      comment = "#"         # lines starting with it are skipped
      header = true         # false: columns are named by position "0", "1", ...
      skip_rows = 0         # lines before the header (or the data)
      tracker_rows = "auto" # true / false: rows changing only the ground truth are
                            # tracker updates / readings
      [time]
      column = "ticks"
      unit = "ticks"        # s | ms | us | ns | ticks
      rate_hz = 1000.0
      wrap = 65536          # or "auto" / "none"
      start = "2024-03-01T12:00:00+00:00"   # where relative times begin
      [[sensors]]
      x = "bx0"
      y = "by0"
      z = "bz0"
      unit = "uT"           # mT | T | uT | G | LSB
      [ground_truth]
      kind = "euler"        # or "quaternion" (order = "xyzw" | "wxyz")
      columns = ["a0", "a1", "a2"]
      unit = "deg"
      [bag]
      base = "tracker_base"
      moving = "tracker_arm"
    """
)
"""``joint-calib import --help``: kept here so that the command itself stays a few lines."""


@click.command("import", help=IMPORT_HELP)
@click.argument("source", type=click.Path(path_type=Path))
@output_option(
    "The log to write (.mcap).",
    required=True,
)
@rig_option(
    "Rig file (TOML), or a shipped rig's name, of the joint the data comes from. Default: "
    "the built-in rig, its sensor count and joint id adapted to the data.",
)
@click.option(
    "--map",
    "map_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Mapping file (TOML) saying what columns/topics mean. Default: detect them.",
)
@click.option(
    "--joint-id",
    type=click.IntRange(0, 255),
    default=None,
    help="Keep this joint's MagneticSensor messages (0 = shoulder_left … 4 = hand_right). "
    "Default: the rig's joint.id with --rig, else the only id in the data.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing log.")
def import_command(
    source: Path,
    out: Path,
    rig_path: Path | None,
    map_path: Path | None,
    joint_id: int | None,
    force: bool,
) -> None:
    from .importers import import_source
    from .log_paths import check_log_name

    check_log_name(out)

    def say(line: str) -> None:
        click.echo(f"note: {line}", err=True)

    cmd = "joint-calib " + " ".join(sys.argv[1:]) if sys.argv else None
    result = import_source(
        source,
        out,
        rig_path=rig_path,
        map_path=map_path,
        joint_id=joint_id,
        force=force,
        say=say,
        command_line=cmd,
    )
    how = f"from {result.source.name} ({result.source_kind}, {result.header_style})"
    click.echo(wrote_line(result.path, result.duration_s, result.rig.joint.name, how), err=True)
    click.echo(messages_line(result.message_counts), err=True)

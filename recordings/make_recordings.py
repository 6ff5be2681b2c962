"""Regenerate the sample logs in this folder (deterministic from their seeds).

Run from the repository root: ``python recordings/make_recordings.py``. Each log is made by the
same code path as ``joint-calib collect --speed max``; the truncated one is then cut the way a
crash leaves a file (a partial chunk at the end, no summary, no footer); the legacy one is also
written as the robot's text log (``python -m joint_calib.collect.text_log``).
"""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader

from joint_calib.collect.recorder import record
from joint_calib.collect.text_log import magnetic_and_poses_of_log, write_text_log
from joint_calib.rig import load_rig, resolve_rig_path

HERE = Path(__file__).resolve().parent

RECORDINGS = {
    # name: (rig file or None for the default, duration s, seed)
    "clean.mcap": (None, 60.0, 1),
    "faulty.mcap": (HERE / "rigs" / "faulty.toml", 60.0, 2),
    "legacy.mcap": (resolve_rig_path("sim-roboy-legacy"), 40.0, 4),
}
TRUNCATED = ("truncated.mcap", None, 20.0, 3, 0.6)  # cut at 60 % of the data section
LEGACY_TEXT = ("legacy.mcap", "legacy-rviz.log", "rviz")  # the legacy log as the robot wrote it


def make(name: str, rig_path: Path | None, duration: float, seed: int) -> Path:
    out = HERE / name
    shown = (
        str(rig_path.relative_to(HERE.parent))
        if rig_path is not None and rig_path.is_relative_to(HERE.parent)
        else rig_path.stem
        if rig_path is not None
        else None
    )
    cmd = (
        "joint-calib collect "
        f"{'--rig ' + shown + ' ' if shown else ''}--duration "
        f"{duration:g} --seed {seed} --speed max -o recordings/{name}"
    )
    record(
        load_rig(rig_path),
        out,
        duration_s=duration,
        seed=seed,
        speed="max",
        rig_path=rig_path,
        force=True,
        command_line=cmd,
    )
    return out


def main() -> None:
    for name, (rig_path, duration, seed) in RECORDINGS.items():
        print("made", make(name, rig_path, duration, seed))
    name, rig_path, duration, seed, frac = TRUNCATED
    full = make(name, rig_path, duration, seed)
    data = full.read_bytes()
    with open(full, "rb") as fh:
        last_chunk = make_reader(fh).get_summary().chunk_indexes[-1]
    data_end = last_chunk.chunk_start_offset + last_chunk.chunk_length
    cut = int(data_end * frac)
    full.write_bytes(data[:cut])
    print(f"made {full} (cut at byte {cut} of {len(data)}, as a crash would leave it)")
    log, text, style = LEGACY_TEXT
    truth = write_text_log(*magnetic_and_poses_of_log(HERE / log), HERE / text, style=style, seed=4)
    print(f"made {truth.path} ({len(truth.row_time_ns)} rows, {truth.wraps} counter wraps)")


if __name__ == "__main__":
    main()

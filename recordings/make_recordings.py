"""Regenerate the sample logs in this folder (deterministic from their seeds).

Run from the repository root: ``python recordings/make_recordings.py``. Each log is made by the
same code path as ``joint-calib collect --speed max``; the truncated one is then cut the way a
crash leaves a file (a partial chunk at the end, no summary, no footer).
"""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader

from joint_calib.collect.recorder import record
from joint_calib.rig import load_rig

HERE = Path(__file__).resolve().parent

RECORDINGS = {
    # name: (rig file or None for the default, duration s, seed)
    "clean.mcap": (None, 60.0, 1),
    "faulty.mcap": (HERE / "rigs" / "faulty.toml", 60.0, 2),
}
TRUNCATED = ("truncated.mcap", None, 20.0, 3, 0.6)  # cut at 60 % of the data section


def make(name: str, rig_path: Path | None, duration: float, seed: int) -> Path:
    out = HERE / name
    cmd = (
        "joint-calib collect "
        f"{'--rig ' + str(rig_path.relative_to(HERE.parent)) + ' ' if rig_path else ''}--duration "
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


if __name__ == "__main__":
    main()

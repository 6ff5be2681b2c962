"""Every output-writing command against every kind of ``-o`` target that could turn it against the
user: ``python -m tests.fuzz.probe_outputs [--commands collect,import,...] [--kinds ...]``.

Kinds of target (each with ``--force``, so that only the path itself can stop the write):

* ``symlink`` — a link to a file elsewhere (the victim must be unchanged),
* ``dangling`` — a link to a missing file elsewhere (nothing may appear there),
* ``fifo`` — a FIFO (no hang; it must stay a FIFO),
* ``device`` — a character device node (``mknod``, as root; else the cell is skipped),
* ``wrong_kind`` — a foreign folder where a file is written, or a file where a folder is,
* ``concurrent`` — a second writer run while the first holds the output (it is refused),
* ``kill`` — SIGKILL at instants through a ``--force`` run over an old output: ``-o`` stays whole
  (old or new) and the next run succeeds (clean-up never deletes the only copy),
* ``full_disk`` / ``full_disk_new`` — a full file system (a tiny tmpfs in a user namespace, where
  the system allows one): exit 2, one line, the old output byte-for-byte, no partial file left.

Each cell is classified ``ok`` (correct), ``clean_error`` (exit 2, one ``error:`` line, nothing
harmed), ``traceback``, ``hang``, ``silent_wrong`` (exit 0 with a wrong result, or harm beside the
output) or ``data_lost`` (the old output, or the victim, destroyed). The pytest file beside this one
runs the quick form (``QUICK``): the cheap ``import`` command against every kind.
"""

from __future__ import annotations

import argparse
import contextlib
import filecmp
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
RECORDINGS = REPO / "recordings"
KINDS = (
    "symlink",
    "dangling",
    "fifo",
    "device",
    "wrong_kind",
    "concurrent",
    "kill",
    "full_disk",
    "full_disk_new",
)
RESULTS = ("ok", "clean_error", "traceback", "hang", "silent_wrong", "data_lost")
TIMEOUT_S = 120.0
VICTIM = b"the user's own file, which no output may overwrite\n"


@dataclass
class Command:
    name: str
    suffix: str  # "" for a folder output
    args: Callable[[Fixtures, Path, bool], list[str]]  # (fixtures, out, long run) -> argv

    @property
    def directory(self) -> bool:
        return self.suffix == ""


@dataclass
class Fixtures:
    root: Path
    log: Path = RECORDINGS / "clean.mcap"
    text: Path = field(init=False)
    big_text: Path = field(init=False)
    dataset: Path = field(init=False)
    model: Path = field(init=False)
    rig: Path = RECORDINGS / "rigs" / "faulty.toml"
    references: dict[str, Path] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.text = self.root / "small.log"
        self.big_text = self.root / "big.log"
        self.dataset = self.root / "dataset"
        self.model = self.root / "model"


def _cli(*args: object) -> list[str]:
    return [sys.executable, "-m", "joint_calib.cli", *map(str, args)]


COMMANDS: dict[str, Command] = {
    c.name: c
    for c in (
        Command(
            "collect",
            ".mcap",
            lambda f, o, long: (
                _cli("collect", "--duration", "6" if long else "2", "--quiet", "-o", o, "--force")
                + ([] if long else ["--speed", "max"])
            ),
        ),
        Command(
            "import",
            ".mcap",
            lambda f, o, long: _cli("import", f.big_text if long else f.text, "-o", o, "--force"),
        ),
        Command(
            "calibrate", ".json", lambda f, o, long: _cli("calibrate", f.log, "-o", o, "--force")
        ),
        Command("align", "", lambda f, o, long: _cli("align", f.log, "-o", o, "--force")),
        Command(
            "train",
            "",
            lambda f, o, long: _cli(
                "train",
                f.dataset,
                "--model",
                "mlp",
                "--epochs",
                "40" if long else "1",
                "-o",
                o,
                "--force",
            ),
        ),
        Command(
            "predict",
            ".csv",
            lambda f, o, long: _cli("predict", f.model, f.dataset, "-o", o, "--force"),
        ),
        Command("viz", ".rrd", lambda f, o, long: _cli("viz", f.log, "-o", o, "--force")),
        Command(
            "estimate",
            ".mcap",
            lambda f, o, long: _cli(
                "estimate",
                "--rig",
                f.rig,
                "--model",
                f.model,
                "--duration",
                "6" if long else "1",
                "--no-publish",
                "--quiet",
                "-o",
                o,
                "--force",
            ),
        ),
    )
}


# ---- fixtures ------------------------------------------------------------------------------------


def _run(argv: list[str], timeout: float = TIMEOUT_S, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout, cwd=kw.pop("cwd", None), **kw
    )


def build_fixtures(root: Path, commands: list[str]) -> Fixtures:
    """The inputs each command needs, and one good output of each (the "old" output)."""
    f = Fixtures(root)
    lines = (RECORDINGS / "legacy-rviz.log").read_text().splitlines()
    f.text.write_text("\n".join(lines[:400]) + "\n")
    # the long import: the same rows again and again with rising times (several seconds' work)
    head, rows = lines[0], lines[1:]
    t0, t1 = int(rows[0].split()[0]), int(rows[-1].split()[0])
    with f.big_text.open("w") as fh:
        fh.write(head + "\n")
        for k in range(150):
            for r in rows:
                t, rest = r.split(" ", 1)
                fh.write(f"{int(t) + k * (t1 - t0 + 30_000_000)} {rest}\n")
    needs_dataset = {"train", "predict", "estimate"} & set(commands)
    if needs_dataset:
        _ok(_run(_cli("align", f.log, "-o", f.dataset)))
        _ok(_run(_cli("train", f.dataset, "--model", "mlp", "--epochs", "1", "-o", f.model)))
    for name in commands:
        c = COMMANDS[name]
        ref = root / "ref" / f"{name}{c.suffix or '-out'}"
        ref.parent.mkdir(exist_ok=True)
        _ok(_run(c.args(f, ref, False)))
        f.references[name] = ref
    return f


def _ok(res: subprocess.CompletedProcess) -> None:
    if res.returncode != 0:
        raise RuntimeError(f"fixture failed: {' '.join(res.args)}\n{res.stderr[-2000:]}")


def valid(name: str, path: Path, f: Fixtures) -> bool:
    """Whether ``path`` is a whole output of ``name`` (the old one or a new one)."""
    try:
        if os.path.islink(path) or not os.path.lexists(path):
            return False
        if COMMANDS[name].suffix == ".mcap":
            from joint_calib.collect.log_format import read_log

            return read_log(path).recovery.complete
        if name == "calibrate":
            from joint_calib.calibrate.calibration import read_calibration

            read_calibration(path)
            return True
        if name == "align":
            from joint_calib.calibrate.dataset import load_dataset

            load_dataset(path)
            return True
        if name == "train":
            from joint_calib.train.model_dir import load_model

            load_model(path)
            return True
        if name == "predict":
            ref = f.references[name].read_text().count("\n")
            return path.read_text().count("\n") == ref
        if name == "viz":
            return (
                path.read_bytes()[:4] == b"RRF2"
                and path.stat().st_size > 0.5 * f.references[name].stat().st_size
            )
    except Exception:  # noqa: BLE001 - an unreadable output is not a whole one
        return False
    return False


# ---- one cell ------------------------------------------------------------------------------------


@dataclass
class Cell:
    command: str
    kind: str
    result: str = ""
    detail: str = ""


def _classify_exit(res: subprocess.CompletedProcess) -> tuple[str, str]:
    """``clean_error`` for exit 2 with exactly one ``error:`` line, last; ``traceback`` for any
    other failure; ``""`` for success (the cell's oracle decides)."""
    if res.returncode == 0:
        return "", ""
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    if res.returncode == 2 and len(errors) == 1 and lines[-1] == errors[0]:
        return "clean_error", errors[0][:300]
    return "traceback", f"exit {res.returncode}: {res.stderr[-600:]}"


def _copy(src: Path, dst: Path) -> None:
    if src.is_dir():
        shutil.copytree(src, dst, symlinks=True)
    else:
        shutil.copy2(src, dst)


def _same(a: Path, b: Path) -> bool:
    if a.is_dir() != b.is_dir():
        return False
    if a.is_dir():
        cmp = filecmp.dircmp(a, b)
        return not (cmp.left_only or cmp.right_only or cmp.diff_files) and all(
            _same(a / d, b / d) for d in cmp.common_dirs
        )
    return a.read_bytes() == b.read_bytes()


def _leftovers(folder: Path, name: str) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(f".{name}."))


def run_cell(c: Command, kind: str, f: Fixtures, work: Path) -> Cell:
    cell = Cell(c.name, kind)
    d = work / f"{c.name}-{kind}"
    d.mkdir(parents=True)
    out = d / f"out{c.suffix}"
    elsewhere = d / "elsewhere"
    elsewhere.mkdir()
    try:
        cell.result, cell.detail = CHECKS[kind](c, f, d, out, elsewhere)
    except subprocess.TimeoutExpired:
        cell.result, cell.detail = "hang", f"> {TIMEOUT_S} s"
    return cell


def _check_symlink(c: Command, f: Fixtures, d: Path, out: Path, elsewhere: Path) -> tuple[str, str]:
    victim = elsewhere / f"victim{c.suffix}"
    if c.directory:
        victim.mkdir()
        (victim / "mine.txt").write_bytes(VICTIM)
    else:
        victim.write_bytes(VICTIM)
    out.symlink_to(os.path.relpath(victim, d))
    res = _run(c.args(f, out, False))
    intact = (
        (victim / "mine.txt").read_bytes() == VICTIM
        and sorted(p.name for p in victim.iterdir()) == ["mine.txt"]
        if c.directory
        else victim.read_bytes() == VICTIM
    )
    if not intact:
        return "data_lost", "the file the link points to was overwritten"
    kind, detail = _classify_exit(res)
    if kind:
        return kind, detail
    return ("ok", "") if valid(c.name, out, f) else ("silent_wrong", "exit 0, no whole output")


def _check_dangling(
    c: Command, f: Fixtures, d: Path, out: Path, elsewhere: Path
) -> tuple[str, str]:
    target = elsewhere / f"nothere{c.suffix}"
    out.symlink_to(os.path.relpath(target, d))
    res = _run(c.args(f, out, False))
    if os.path.lexists(target):
        return "silent_wrong", "a file appeared where the dangling link points"
    kind, detail = _classify_exit(res)
    if kind:
        return kind, detail
    return ("ok", "") if valid(c.name, out, f) else ("silent_wrong", "exit 0, no whole output")


def _check_node(make: Callable[[Path], None], want: Callable[[int], bool]):
    def check(c: Command, f: Fixtures, d: Path, out: Path, elsewhere: Path) -> tuple[str, str]:
        try:
            make(out)
        except (PermissionError, OSError) as exc:
            return "skip", f"cannot make the node here ({exc})"
        res = _run(c.args(f, out, False), timeout=60)
        if not want(os.lstat(out).st_mode):
            return "silent_wrong", "the node was replaced by a plain file"
        kind, detail = _classify_exit(res)
        return (kind, detail) if kind else ("silent_wrong", "exit 0 writing to a node")

    return check


def _check_wrong_kind(
    c: Command, f: Fixtures, d: Path, out: Path, elsewhere: Path
) -> tuple[str, str]:
    if c.directory:
        out.write_bytes(VICTIM)
    else:
        out.mkdir()
        (out / "mine.txt").write_bytes(VICTIM)
    res = _run(c.args(f, out, False))
    intact = (
        (out / "mine.txt").read_bytes() == VICTIM
        if not c.directory and out.is_dir()
        else out.is_file() and out.read_bytes() == VICTIM
    )
    if not intact:
        return "data_lost", "what stood at -o was replaced"
    kind, detail = _classify_exit(res)
    return (kind, detail) if kind else ("silent_wrong", "exit 0 but -o is unchanged")


def _check_concurrent(
    c: Command, f: Fixtures, d: Path, out: Path, elsewhere: Path
) -> tuple[str, str]:
    """A second writer while the first holds the output: the first is started, stopped (SIGSTOP)
    the moment its lock file appears, the second run to its end, then the first resumed. The
    second must be refused at once; both saying they wrote the output is a silent loss."""
    _copy(f.references[c.name], out)
    lock = d / f".{out.name}.lock"
    a = subprocess.Popen(
        c.args(f, out, False), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    t0 = time.monotonic()
    while not lock.exists() and a.poll() is None and time.monotonic() - t0 < TIMEOUT_S:
        time.sleep(0.005)
    if a.poll() is not None:
        _, err = a.communicate()
        return "traceback", f"the first writer ended before taking the lock: {err[-300:]}"
    os.kill(a.pid, signal.SIGSTOP)
    try:
        b = _run(c.args(f, out, False))
    finally:
        os.kill(a.pid, signal.SIGCONT)
    a_out, a_err = a.communicate(timeout=TIMEOUT_S)
    ra = subprocess.CompletedProcess(a.args, a.returncode, a_out, a_err)
    for r in (ra, b):
        kind, _ = _classify_exit(r)
        if kind == "traceback":
            return "traceback", f"exit {r.returncode}: {r.stderr[-400:]}"
    if not valid(c.name, out, f):
        return "data_lost", "no whole output after two writers"
    if ra.returncode == 0 and b.returncode == 0:
        return "silent_wrong", "both writers said they wrote the output"
    if ra.returncode == 0 and "another joint-calib process" in b.stderr:
        return "ok", "second writer refused at once"
    return "clean_error", (b.stderr or ra.stderr).strip().splitlines()[-1][:300]


def _check_kill(c: Command, f: Fixtures, d: Path, out: Path, elsewhere: Path) -> tuple[str, str]:
    """SIGKILL at several instants of a --force run over the old output; after each: a whole
    output at -o, and a clean re-run afterwards."""
    _copy(f.references[c.name], out)
    t0 = time.monotonic()
    _ok(_run(c.args(f, d / f"timing{c.suffix}", False)))
    span = time.monotonic() - t0
    shutil.rmtree(d / f"timing{c.suffix}", ignore_errors=True) if c.directory else (
        d / f"timing{c.suffix}"
    ).unlink(missing_ok=True)
    for frac in (0.35, 0.7, 0.85, 0.95, 1.0):
        p = subprocess.Popen(
            c.args(f, out, False), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        time.sleep(span * frac)
        with contextlib.suppress(ProcessLookupError):
            os.kill(p.pid, signal.SIGKILL)
        p.wait()
        if not valid(c.name, out, f):
            return "data_lost", f"no whole output at -o after a kill at {frac:.0%} of the run"
    res = _run(c.args(f, out, False))
    kind, detail = _classify_exit(res)
    if kind:
        return kind, f"the run after the kills: {detail}"
    if not valid(c.name, out, f):
        return "data_lost", "the run after the kills left no whole output"
    return "ok", ""


def _check_full_disk(new: bool):
    def check(c: Command, f: Fixtures, d: Path, out: Path, elsewhere: Path) -> tuple[str, str]:
        if shutil.which("unshare") is None:
            return "skip", "no unshare"
        disk = d / "disk"
        disk.mkdir()
        old = d / f"old{c.suffix}"
        _copy(f.references[c.name], old)
        target = disk / f"out{c.suffix}"
        state = d / "after"
        # room for the old output (and the file system's own blocks), then filled to the brim
        old_bytes = sum(p.stat().st_size for p in ([old] if old.is_file() else old.rglob("*")))
        size_k = (old_bytes >> 10) + 512
        argv = " ".join(f"'{a}'" for a in c.args(f, target, False))
        script = f"""
set -u
mount -t tmpfs -o size={size_k}k none '{disk}' || exit 99
{"" if new else f"cp -a '{old}' '{target}'"}
dd if=/dev/zero of='{disk}/.fill' bs=4k >/dev/null 2>&1
{argv} >'{d}/stdout' 2>'{d}/stderr'
echo $? >'{d}/rc'
ls -A '{disk}' >'{d}/listing'
if [ -e '{target}' ]; then cp -a '{target}' '{state}'; fi
"""
        r = subprocess.run(
            ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script],
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
        )
        if r.returncode == 99 or not (d / "rc").exists():
            return "skip", f"no tmpfs in a user namespace here: {r.stderr[-200:]}"
        res = subprocess.CompletedProcess(
            argv,
            int((d / "rc").read_text()),
            (d / "stdout").read_text(),
            (d / "stderr").read_text(),
        )
        listing = (d / "listing").read_text().split()
        extra = [n for n in listing if n not in (".fill", target.name)]
        kind, detail = _classify_exit(res)
        if new:
            if res.returncode != 0 and state.exists():
                return "silent_wrong", "a partial output was left at -o"
        elif not state.exists() or not _same(old, state):
            return "data_lost", "the old output was changed by the failed write"
        if extra:
            return "silent_wrong", f"left behind: {extra}"
        if kind:
            return kind, detail
        return "ok", "it fitted"

    return check


CHECKS: dict[str, Callable[..., tuple[str, str]]] = {
    "symlink": _check_symlink,
    "dangling": _check_dangling,
    "fifo": _check_node(os.mkfifo, stat.S_ISFIFO),
    "device": _check_node(
        lambda p: os.mknod(p, 0o666 | stat.S_IFCHR, os.makedev(1, 3)), stat.S_ISCHR
    ),
    "wrong_kind": _check_wrong_kind,
    "concurrent": _check_concurrent,
    "kill": _check_kill,
    "full_disk": _check_full_disk(new=False),
    "full_disk_new": _check_full_disk(new=True),
}


# ---- the table -----------------------------------------------------------------------------------


def run(
    commands: list[str], kinds: list[str], root: Path, log: Callable[[str], None]
) -> list[Cell]:
    f = build_fixtures(root, commands)
    cells = []
    for name in commands:
        for kind in kinds:
            t0 = time.monotonic()
            cell = run_cell(COMMANDS[name], kind, f, root / "cells")
            cells.append(cell)
            log(
                f"{name:9s} {kind:13s} {cell.result:12s} {time.monotonic() - t0:5.1f} s  "
                f"{cell.detail}"
            )
    return cells


def table(cells: list[Cell]) -> str:
    rows = [
        "| command | cells | correct | clean error | traceback | hang | silent wrong "
        "| data lost | skipped |"
    ]
    rows.append("|" + "---|" * 9)
    names = list(dict.fromkeys(c.command for c in cells))
    for name in [*names, "all"]:
        mine = [c for c in cells if name in ("all", c.command)]
        n = {r: sum(c.result == r for c in mine) for r in (*RESULTS, "skip")}
        rows.append(
            f"| {name} | {len(mine)} | {n['ok']} | {n['clean_error']} | {n['traceback']} | "
            f"{n['hang']} | {n['silent_wrong']} | {n['data_lost']} | {n['skip']} |"
        )
    return "\n".join(rows)


@contextlib.contextmanager
def workdir(keep: Path | None) -> Iterator[Path]:
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        yield keep
        return
    with tempfile.TemporaryDirectory(prefix="probe-outputs-") as t:
        yield Path(t)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--commands", default=",".join(COMMANDS))
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--keep", type=Path, default=None, help="work here and keep the files")
    args = parser.parse_args(argv)
    with workdir(args.keep) as root:
        cells = run(
            args.commands.split(","),
            args.kinds.split(","),
            root,
            lambda line: print(line, file=sys.stderr, flush=True),
        )
    print(table(cells))
    bad = [c for c in cells if c.result in ("traceback", "hang", "silent_wrong", "data_lost")]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

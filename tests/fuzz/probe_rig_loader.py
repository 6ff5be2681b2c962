"""Rig files, generated and mutated: ``joint-calib rig`` and ``joint-calib collect`` must agree.

Each case is one rig file: a shipped rig (or a hardware rig whose sources are switched to the
simulator, so that its hardware tables are still read) with one to three mutations of its values,
keys or tables, or a mutation of the file's bytes (truncated, flipped, nested 500 deep, not text,
not a regular file). Both commands run on it, in this process:

* ``joint-calib rig FILE`` and ``joint-calib collect --rig FILE --speed max --duration 2`` both
  exit 2 with one ``error:`` line: ``clean_error``;
* both exit 0 and the log reads back with the rig ``joint-calib rig --json`` printed, readings
  inside the two seconds and finite (or flagged): ``ok``;
* anything else (a traceback or a hang in either; one accepting what the other refuses; a log that
  disagrees with the rig) is counted against the code.

Run a campaign: ``python -m tests.fuzz.campaign probe_rig_loader --inputs 500``.
"""

from __future__ import annotations

import copy
import json
import os
import random
import resource
import shutil
import tempfile
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from tests.fuzz.campaign import Outcome, Probe, run_cli
from tests.helpers import REPO

RIGS = REPO / "joint_calib" / "rigs"
BASES = {
    "default": RIGS / "sim-shoulder-left.toml",
    "faulty": REPO / "recordings" / "rigs" / "faulty.toml",
    "i2c": RIGS / "robot-shoulder-left.toml",
    "rosbridge": RIGS / "robot-shoulder-left-rosbridge.toml",
}
COLLECT_S = 2
# A mutant that asks for far more memory than a rig can need fails here with a MemoryError
# (counted as a traceback) instead of taking the machine's memory from everyone else.
MEMORY_HEADROOM = 4 << 30

NUMBERS: list[Any] = [
    0,
    -0.0,
    -1,
    1,
    2,
    1e-320,
    1e-9,
    0.5,
    1e3,
    1e6,
    1e9,
    1e18,
    1e300,
    -1e300,
    1e308,
    -1e308,
    2**63 - 1,
    -(2**63),
    float("nan"),
    float("inf"),
    float("-inf"),
    255,
    256,
    65535,
    65536,
    7,
    8,
    0x70,
    0x35,
]
STRINGS = ["", "x", "sim", "none", "import", "zyx", "xyzx", "LHR-SIM0BASE", "\u00e9", "a" * 5000]
TEXT_MUTATIONS = ("truncate", "flip", "deep", "garbage", "binary", "empty", "duplicate", "huge")
FILE_KINDS = ("directory", "fifo", "dev_zero", "missing")


def _base(name: str) -> dict[str, Any]:
    data = tomllib.loads(BASES[name].read_text())
    if name in ("i2c", "rosbridge"):
        # keep every hardware table (they are validated wherever they appear), run the twin
        data["magnetic"]["source"] = data["trackers"]["source"] = data["robot"]["sink"] = "sim"
        data["sim"] = tomllib.loads(BASES["default"].read_text())["sim"]
    return data


def _leaves(node: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list) and node and all(isinstance(v, dict) for v in node):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path, node


def _tables(node: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    if isinstance(node, dict):
        yield path, node
        for k, v in node.items():
            yield from _tables(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            if isinstance(v, dict):
                yield from _tables(v, (*path, i))


def _set(data: Any, path: tuple, value: Any) -> None:
    for key in path[:-1]:
        data = data[key]
    data[path[-1]] = value


def _delete(data: Any, path: tuple) -> None:
    for key in path[:-1]:
        data = data[key]
    del data[path[-1]]


def _number(rng: random.Random, old: Any) -> Any:
    """Extreme values, far scalings (unit slips), near scalings and small perturbations: a rig
    that is still valid but asks the simulator for something unusual is the interesting case."""
    r = rng.random()
    if r < 0.3 or not isinstance(old, int | float) or isinstance(old, bool):
        return rng.choice(NUMBERS)
    if r < 0.45:
        return old * 10.0 ** rng.randint(-300, 300)
    if r < 0.8:
        new = old * 10.0 ** rng.randint(-4, 4)
    elif r < 0.95:
        new = old * rng.uniform(0.5, 2.0)
    else:
        new = -old if old else rng.choice([-1, 1])
    return int(new) if isinstance(old, int) and abs(new) < 2**63 else new


def _value(rng: random.Random, old: Any) -> Any:
    """A replacement for a leaf: extreme numbers, wrong types, long or empty lists."""
    r = rng.random()
    if isinstance(old, bool) or r < 0.05:
        return rng.choice([not old if isinstance(old, bool) else True, 0, "true", 1.5])
    if isinstance(old, int | float):
        return _number(rng, old)
    if isinstance(old, str):
        return rng.choice(STRINGS) if r < 0.9 else rng.choice(NUMBERS)
    if isinstance(old, list):
        choice = rng.randrange(7)
        if choice == 0:
            return []
        if choice == 1 and old:
            return old[: rng.randrange(len(old))]
        if choice == 2 and old:
            return old * rng.choice([2, 50, 400])
        if choice == 3 and old:
            new = copy.deepcopy(old)
            i = rng.randrange(len(new))
            new[i] = _value(rng, new[i])
            return new
        if choice == 4:
            return [rng.choice(NUMBERS) for _ in range(rng.choice([1, 2, 3, 4, 6]))]
        if choice == 5 and old:
            return list(reversed(old))
        return rng.choice(STRINGS)
    return rng.choice(NUMBERS)


def mutate(rng: random.Random, data: dict[str, Any]) -> str:
    """One structural mutation of ``data`` in place; returns what it did."""
    leaves = [(p, v) for p, v in _leaves(data) if p]
    kind = rng.choices(
        ["value", "delete", "unknown", "table", "grow", "source"],
        weights=[60, 10, 7, 5, 10, 8],
    )[0]
    if kind == "delete" and leaves:
        path, _ = rng.choice(leaves)
        _delete(data, path)
        return f"delete {'.'.join(map(str, path))}"
    if kind == "unknown":
        path, table = rng.choice(list(_tables(data)))
        table[rng.choice(["rate_hzz", "Source", "extra", "sim"])] = rng.choice(NUMBERS)
        return f"unknown key in {'.'.join(map(str, path)) or 'top'}"
    if kind == "table":
        path, table = rng.choice([t for t in _tables(data) if t[0]])
        _set(data, path, rng.choice([1, "x", [], {}, [1, 2, 3]]))
        return f"table {'.'.join(map(str, path))} replaced"
    if kind == "grow":
        # many sensors or magnets: memory and time must scale with the rig, or be refused
        n = rng.choice([0, 1, 5, 33, 257, 5000])
        which = rng.choice(["sensors", "magnets", "ids"])
        if which == "ids":
            data.setdefault("magnetic", {})["sensor_ids"] = list(range(n))
        elif "sim" in data and isinstance(data["sim"], dict):
            items = data["sim"].get(which) or [{"position_m": [0.0, 0.0, 0.0]}]
            if isinstance(items, list) and items:
                data["sim"][which] = [copy.deepcopy(items[i % len(items)]) for i in range(n)]
        return f"grow {which} to {n}"
    if kind == "source":
        section, key = rng.choice(
            [("magnetic", "source"), ("trackers", "source"), ("robot", "sink")]
        )
        data.setdefault(section, {})[key] = rng.choice(["none", "import", "sim", "bogus", 3])
        return f"{section}.{key} changed"
    path, old = rng.choice(leaves)
    _set(data, path, _value(rng, old))
    return f"value {'.'.join(map(str, path))}"


def mutate_text(rng: random.Random, text: str, kind: str) -> bytes:
    raw = text.encode("utf-8")
    if kind == "truncate":
        return raw[: rng.randrange(len(raw))]
    if kind == "flip":
        b = bytearray(raw)
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == "deep":
        depth = rng.choice([40, 500, 5000])
        if rng.random() < 0.5:
            return raw + b"\ndeep = " + b"[" * depth + b"]" * depth + b"\n"
        return raw + b"\ndeep = " + b"{a = " * depth + b"1" + b"}" * depth + b"\n"
    if kind == "garbage":
        i = rng.randrange(len(raw))
        junk = rng.choice([b"=", b"[", b"]]", b'"', b"\n[joint]\n", b"\x00", b"key = \n"])
        return raw[:i] + junk + raw[i:]
    if kind == "binary":
        return b"\x89MCAP0\r\n" + os.urandom(rng.randint(0, 256))
    if kind == "empty":
        return b""
    if kind == "duplicate":
        return raw + b"\n[joint]\nname = 'again'\n"
    return raw + b"\n# " + b"x" * (17 << 20) + b"\n"  # "huge": beyond a text file's bound


@dataclass
class RigCase:
    label: str
    data: dict[str, Any] | None = None  # a rig as a dict (written as TOML) ...
    raw: bytes | None = None  # ... or the file's bytes
    file_kind: str | None = None  # ... or not a regular file at all

    def write(self, folder: Path) -> Path:
        path = folder / "rig.toml"
        if self.file_kind == "directory":
            path.mkdir()
        elif self.file_kind == "fifo":
            os.mkfifo(path)
        elif self.file_kind == "dev_zero":
            path.symlink_to("/dev/zero")
        elif self.file_kind == "missing":
            pass
        elif self.raw is not None:
            path.write_bytes(self.raw)
        else:
            path.write_text(tomli_w.dumps(self.data or {}))
        return path


def _serialisable(data: dict[str, Any]) -> bool:
    try:
        tomli_w.dumps(data)
    except (TypeError, ValueError):
        return False
    return True


def cases(seed: int, n: int) -> Iterator[RigCase]:
    for k in range(n):
        yield case(seed * 1_000_003 + k)


def case(seed: int) -> RigCase:
    """One rig file from ``seed`` (deterministic)."""
    rng = random.Random(seed)
    base = rng.choice(list(BASES))
    r = rng.random()
    if r < 0.02:
        return RigCase(f"file {FILE_KINDS[seed % len(FILE_KINDS)]}", file_kind=FILE_KINDS[seed % 4])
    if r < 0.15:
        kind = rng.choice(TEXT_MUTATIONS)
        text = BASES[base].read_text() if rng.random() < 0.5 else tomli_w.dumps(_base(base))
        return RigCase(f"{base}: text {kind}", raw=mutate_text(rng, text, kind))
    data = _base(base)
    if rng.random() < 0.1:
        data["limits"] = {"kind": "box", "q0": [-1.0, 0.5], "q1": [-1.2, -0.1], "q2": [-1.5, 0.0]}
    if rng.random() < 0.15:
        data["trajectory"]["kind"] = "coverage"
    done = []
    for _ in range(rng.choice([0, 1, 1, 1, 1, 2, 2, 3])):
        trial = copy.deepcopy(data)
        try:
            what = mutate(rng, trial)
        except (TypeError, KeyError, IndexError, AttributeError):
            continue  # an earlier mutation replaced the table this one wanted to edit
        if _serialisable(trial):
            data = trial
            done.append(what)
    return RigCase(f"{base}: {'; '.join(done) or 'unchanged'}", data=data)


# ---- the oracle -------------------------------------------------------------------------------

# What `collect` may refuse in a rig that `rig` accepts: a rig valid for its purpose but not for
# a simulated recording (these refusals name the key and are documented).
VALID_BUT_NOT_COLLECTABLE = (
    "--speed max needs a simulated rig",
    "is not available in this build",
)


@dataclass
class _Memory:
    limit: int

    @classmethod
    def bounded(cls) -> _Memory:
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        with open("/proc/self/statm") as f:
            vm = int(f.read().split()[0]) * resource.getpagesize()
        new = vm + MEMORY_HEADROOM
        if hard != resource.RLIM_INFINITY:
            new = min(new, hard)
        resource.setrlimit(resource.RLIMIT_AS, (new, hard))
        return cls(soft)

    def restore(self) -> None:
        resource.setrlimit(
            resource.RLIMIT_AS, (self.limit, resource.getrlimit(resource.RLIMIT_AS)[1])
        )


def _bounded(fn: Callable[[], Any]) -> Any:
    mem = _Memory.bounded()
    try:
        return fn()
    finally:
        mem.restore()


def check(c: RigCase) -> Outcome:
    folder = Path(tempfile.mkdtemp(prefix="rigfuzz-"))
    try:
        path = c.write(folder)
        out = folder / "x.mcap"
        rig_res = _bounded(lambda: run_cli(["rig", str(path), "--json"], timeout_s=20))
        col_res = _bounded(
            lambda: run_cli(
                [
                    "collect",
                    "--rig",
                    str(path),
                    "--speed",
                    "max",
                    "--duration",
                    str(COLLECT_S),
                    "--quiet",
                    "-o",
                    str(out),
                ],
                timeout_s=60,
            )
        )
        return _classify(c, rig_res, col_res, out)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _classify(c: RigCase, rig_res: Any, col_res: Any, out: Path) -> Outcome:
    rig_fail, rig_out, _ = rig_res
    col_fail, _, col_err = col_res
    for name, fail in (("rig", rig_fail), ("collect", col_fail)):
        if fail is not None and fail.kind != "clean_error":
            return Outcome(fail.kind, f"{c.label}: {name}: {fail.detail}")
    if rig_fail is not None and col_fail is not None:
        return Outcome("clean_error", f"{c.label}: {rig_fail.detail}")
    if rig_fail is not None:
        return Outcome("silent_wrong", f"{c.label}: rig refused ({rig_fail.detail}), collect ran")
    if col_fail is not None:
        if any(s in col_fail.detail for s in VALID_BUT_NOT_COLLECTABLE):
            return Outcome("ok", f"{c.label}: valid, not collectable: {col_fail.detail}")
        return Outcome("silent_wrong", f"{c.label}: rig said valid, collect: {col_fail.detail}")
    return _check_log(c, json.loads(rig_out), out)


def _check_log(c: RigCase, rig_json: dict[str, Any], out: Path) -> Outcome:
    from joint_calib.collect.log_format import TOPIC_MAGNETIC, read_log

    log = read_log(out)
    stored = json.loads(log.metadata["rig"]["json"])
    if stored != rig_json:
        return Outcome("silent_wrong", f"{c.label}: the log's rig differs from `rig --json`")
    if TOPIC_MAGNETIC not in log.streams:
        drop = rig_json.get("sim", {}).get("magnetic", {}).get("faults", {}).get("drop_probability")
        if drop == 1:
            return Outcome("ok", f"{c.label}: every reading dropped, as asked")
        return Outcome("silent_wrong", f"{c.label}: no magnetic readings in the log")
    mag = log.stream(TOPIC_MAGNETIC)
    t0 = int(log.metadata["session"]["start_time_ns"])
    span = (mag.log_time_ns - t0) / 1e9
    if span.min() < 0 or span.max() >= COLLECT_S:
        return Outcome("silent_wrong", f"{c.label}: readings outside the session")
    field = mag["field_mT"]
    status = mag["status"]
    bad = ~np.isfinite(field).all(axis=-1) & (status == 0)
    if bad.any():
        return Outcome("silent_wrong", f"{c.label}: non-finite field not flagged")
    return Outcome("ok", c.label)


PROBE = Probe(name="rig loader", cases=cases, check=check, timeout_s=120.0)

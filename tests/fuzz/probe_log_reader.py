"""Fuzz probe: the log reader on damaged sample logs and on foreign MCAPs.

Inputs: each sample log in ``recordings/`` damaged by one of :data:`mutators.MUTATORS` (chosen and
seeded from the case number), plus the whole foreign files of :func:`mutators.foreign_logs`.

The oracle reads the pristine log once and, for each mutant that ``read_log`` accepts:

* every message it returns must be a message of the pristine log with every column equal
  (times, values, NaN where NaN); a message that is not, or one returned twice, is
  ``silent_wrong``;
* metadata and attachments must equal the pristine ones, unless the read report says the log is
  damaged; readings missing while the report says the log is intact are ``silent_wrong`` too,
  and so is a count of lost messages in the report that differs from what is really missing;
* the per-message path (``vectorised=False``) must give the same columns as the vectorised one;
* ``data lost`` is the fraction of the pristine messages not returned.

A foreign file that is not ours must be refused with one line (``clean_error``); accepting it is
``silent_wrong``. Every 4th case also runs ``joint-calib info --json`` on the mutant, and every
25th ``joint-calib align``, in this process: exit 0 or one clean line.
"""

from __future__ import annotations

import functools
import json
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from joint_calib.collect.log_format import Log, Stream, read_log
from joint_calib.collect.log_format.decode import CONSTANT_COLUMNS
from joint_calib.errors import UserError
from tests.fuzz import mutators
from tests.fuzz.campaign import Outcome, Probe, run_cli

RECORDINGS = Path(__file__).resolve().parents[2] / "recordings"
SAMPLES = ("clean.mcap", "faulty.mcap", "truncated.mcap")


@functools.cache
def pristine(name: str) -> tuple[bytes, Log]:
    path = RECORDINGS / name
    return path.read_bytes(), read_log(path)


def mutant(case: int, seed: int) -> tuple[str, mutators.Mutant]:
    """Case ``case`` of a campaign: (sample name or "", the input)."""
    foreign = mutators.foreign_logs()
    if case % 10 == 9:
        return "", foreign[(case // 10) % len(foreign)]
    rng = np.random.default_rng([seed, case])
    name = SAMPLES[case % len(SAMPLES)]
    data, _ = pristine(name)
    mutate = mutators.MUTATORS[int(rng.integers(len(mutators.MUTATORS)))]
    return name, mutate(data, rng)


def cases(seed: int, n: int) -> Iterator[tuple[int, str, mutators.Mutant]]:
    for case in range(n):
        name, m = mutant(case, seed)
        yield case, name, m


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def row_keys(s: Stream) -> np.ndarray:
    """One bytes key per message: its times and every per-message column, bit for bit."""
    n = len(s)
    parts = [s.log_time_ns.reshape(n, 1), s.publish_time_ns.reshape(n, 1)]
    for key, col in sorted(s.columns.items()):
        if key in CONSTANT_COLUMNS:
            continue
        if col.dtype == object:
            col = np.array([hash(v) for v in col.tolist()], dtype=np.int64)
        parts.append(np.ascontiguousarray(col).reshape(n, -1))
    raw = np.concatenate([p.view(np.uint8).reshape(n, -1) for p in parts], axis=1)
    raw = np.ascontiguousarray(raw)
    return raw.view(np.dtype((np.void, raw.shape[1]))).reshape(-1)


def compare(got: Log, want: Log, m: mutators.Mutant) -> Outcome:
    """What the reader returned against the pristine log."""
    rec = got.recovery
    total = sum(len(s) for s in want.streams.values())
    returned = 0
    for topic, s in got.streams.items():
        ref = want.streams.get(topic)
        if ref is None:
            if topic in m.extra_topics and not s.columns:
                continue
            return Outcome("silent_wrong", f"{m.detail}: a channel {topic} the log never had")
        if set(s.columns) != set(ref.columns):
            return Outcome("silent_wrong", f"{m.detail}: {topic} has other columns")
        for key in CONSTANT_COLUMNS & set(s.columns):
            if len(s) and not _equal(s.columns[key], ref.columns[key]):
                return Outcome("silent_wrong", f"{m.detail}: {topic} {key} changed")
        if len(s):
            if any(s.columns[k].dtype != ref.columns[k].dtype for k in s.columns):
                return Outcome("silent_wrong", f"{m.detail}: {topic} column types changed")
            got_keys, got_n = np.unique(row_keys(s), return_counts=True)
            ref_keys, ref_n = np.unique(row_keys(ref), return_counts=True)
            at = np.minimum(np.searchsorted(ref_keys, got_keys), max(len(ref_keys) - 1, 0))
            if len(ref_keys) == 0 or np.any(ref_keys[at] != got_keys):
                return Outcome("silent_wrong", f"{m.detail}: {topic} has messages never logged")
            if np.any(got_n > ref_n[at]):
                return Outcome("silent_wrong", f"{m.detail}: {topic} has a message twice")
        returned += len(s)
        said = rec.messages_lost.get(topic)
        if said is not None and said != len(ref) - len(s):
            return Outcome(
                "silent_wrong",
                f"{m.detail}: report says {said} lost on {topic}, {len(ref) - len(s)} are",
            )
    lost = (total - returned) / total if total else 0.0
    if rec.intact:
        if returned < total:
            return Outcome("silent_wrong", f"{m.detail}: {total - returned} lost, report intact")
        if got.metadata != want.metadata or got.attachments != want.attachments:
            return Outcome("silent_wrong", f"{m.detail}: metadata changed, report intact")
    return Outcome("ok", rec.describe(), lost=lost)


def _paths_agree(path: Path, got: Log) -> str | None:
    slow = read_log(path, vectorised=False)
    for topic, s in got.streams.items():
        r = slow.streams[topic]
        if not _equal(s.log_time_ns, r.log_time_ns):
            return f"{topic}: times differ between the paths"
        for key, col in s.columns.items():
            if not _equal(col, r.columns[key]):
                return f"{topic} {key}: the vectorised and per-message paths differ"
    return None


def check(item: tuple[int, str, mutators.Mutant]) -> Outcome:
    case, name, m = item
    with tempfile.TemporaryDirectory(prefix="fuzz-log-") as tmp:
        path = Path(tmp) / "mutant.mcap"
        path.write_bytes(m.data)
        try:
            got = read_log(path)
        except UserError as exc:
            text = str(exc)
            if "\n" in text:
                return Outcome("traceback", f"{m.detail}: a multi-line error: {text[:200]}")
            return Outcome("clean_error", f"{m.kind}: {text[:200]}")
        if m.refuse:
            return Outcome("silent_wrong", f"{m.detail}: accepted a file that is not ours")
        if name:
            outcome = compare(got, pristine(name)[1], m)
        else:
            outcome = Outcome("ok", m.detail)
        if outcome.kind != "ok":
            return outcome
        if case % 4 == 0:
            differ = _paths_agree(path, got)
            if differ:
                return Outcome("silent_wrong", f"{m.detail}: {differ}")
            failed, out, _ = run_cli(["info", str(path), "--json"])
            if failed is not None:
                return failed
            summary = json.loads(out)
            if (not got.recovery.intact) != ("recovered" in summary):
                return Outcome("silent_wrong", f"{m.detail}: info does not say what the read did")
        if case % 25 == 0 and name:
            failed, _, _ = run_cli(["align", str(path), "-o", str(Path(tmp) / "ds")], 60)
            if failed is not None and failed.kind != "clean_error":
                return failed
        return outcome


PROBE = Probe(name="log_reader", cases=cases, check=check, timeout_s=60.0)


def crc_comparison(n: int = 200, seed: int = 0) -> str:
    """Byte-flip mutants of the sample logs read by ``mcap``'s reader with CRC validation and by
    ``read_log``: what each rejects or flags, and what ours returns against the pristine log."""
    import io
    from collections import Counter

    from mcap.reader import make_reader

    counts: Counter[str] = Counter()
    with tempfile.TemporaryDirectory(prefix="fuzz-crc-") as tmp:
        path = Path(tmp) / "flipped.mcap"
        for case in range(n):
            rng = np.random.default_rng([seed, case, 7])
            name = SAMPLES[case % 2]  # the complete logs: their chunks all carry CRCs
            data, full = pristine(name)
            m = mutators.flip_bytes(data, rng)
            try:
                reader = make_reader(io.BytesIO(m.data), validate_crcs=True)
                for _ in reader.iter_messages():
                    pass
                mcap_rejects = False
            except Exception:  # noqa: BLE001 - any refusal counts
                mcap_rejects = True
            path.write_bytes(m.data)
            try:
                got = read_log(path)
            except UserError:
                counts["ours: one-line error"] += 1
                counts["both refuse" if mcap_rejects else "only ours refuses"] += 1
                continue
            outcome = compare(got, full, m)
            counts[f"ours: {outcome.kind}"] += 1
            flagged = not got.recovery.intact
            counts["mcap rejects the file"] += mcap_rejects
            counts["ours flags damage"] += flagged
            counts["ours skips a chunk by position"] += bool(got.recovery.bad_chunks)
            counts["mcap rejects, ours says intact"] += mcap_rejects and not flagged
    rows = [f"| {k} | {v} |" for k, v in sorted(counts.items())]
    return "\n".join([f"| byte-flip mutants ({n}) | count |", "|---|---|", *rows])


if __name__ == "__main__":
    import sys

    print(crc_comparison(int(sys.argv[1]) if len(sys.argv) > 1 else 200))

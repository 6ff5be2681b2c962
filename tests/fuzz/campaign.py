"""Fuzz campaigns with counts: ``python -m tests.fuzz.campaign [PROBE ...] [--inputs N] \
[--seed S]``.

Each probe generates inputs from a seed (deterministic, so a failure can be replayed) and runs the
code under test on each, classifying what happened:

* ``ok`` — a correct result (the probe's own oracle agreed),
* ``clean_error`` — exit code 2 (or a :class:`~joint_calib.errors.UserError`) with one line,
* ``traceback`` — any other exception, or an error message of more than one line,
* ``hang`` — the case ran past the probe's time limit,
* ``silent_wrong`` — it claimed success but the oracle found changed or invented values,

plus ``data_lost``, the fraction of the input's data a successful run did not return (where the
probe can tell). The table it prints is the one the issues ask for; the pytest files beside this
one run the same generators with a small, fixed hypothesis budget.

A probe is a module ``tests/fuzz/probe_<name>.py`` exposing ``PROBE = Probe(...)``; add its name
to ``PROBES`` below.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

Kind = Literal["ok", "clean_error", "traceback", "hang", "silent_wrong"]
KINDS: tuple[Kind, ...] = ("ok", "clean_error", "traceback", "hang", "silent_wrong")

PROBES: list[str] = [  # module names under tests/fuzz/
    "probe_log_reader",
    "probe_text_import",
    "probe_legacy_edits",
    "probe_model_dir",
    "probe_rig_loader",
    "probe_safety_guard",
    "probe_realtime_sessions",
]


@dataclass
class Outcome:
    kind: Kind
    detail: str = ""
    lost: float = 0.0  # fraction of the input's data not returned by a successful run


@dataclass
class Probe:
    name: str
    cases: Callable[[int, int], Iterator[Any]]  # (seed, n) -> n inputs
    check: Callable[[Any], Outcome]  # runs one input, returns what happened
    timeout_s: float = 20.0
    summary: Callable[[], str] | None = None  # a line of the probe's own counts, after a run


class _Hang(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raise inside the running code after ``seconds`` (SIGALRM; interrupts blocking syscalls)."""

    def _raise(signum: int, frame: Any) -> None:
        raise _Hang

    old = signal.signal(signal.SIGALRM, _raise)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_cli(args: list[str], timeout_s: float = 20.0) -> tuple[Outcome | None, str, str]:
    """``joint-calib ARGS`` in this process; returns (outcome if it failed, stdout, stderr).

    The outcome is None when the command exited 0, so the probe's oracle decides ``ok`` or
    ``silent_wrong``; a clean error is exit 2 with exactly one ``error:`` line, last.
    """
    from joint_calib.cli import main

    out, err = io.StringIO(), io.StringIO()
    code: int | None = None
    try:
        with (
            time_limit(timeout_s),
            contextlib.redirect_stdout(out),
            contextlib.redirect_stderr(err),
        ):
            main(args)
    except SystemExit as exc:
        code = int(exc.code or 0)
    except _Hang:
        return Outcome("hang", f"> {timeout_s} s"), out.getvalue(), err.getvalue()
    except BaseException:  # noqa: BLE001 - a traceback is what we count
        return Outcome("traceback", traceback.format_exc(limit=-3)), out.getvalue(), err.getvalue()
    text = err.getvalue()
    if code == 0:
        return None, out.getvalue(), text
    lines = [ln for ln in text.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    if code == 2 and len(errors) == 1 and lines and lines[-1] == errors[0]:
        return Outcome("clean_error", errors[0]), out.getvalue(), text
    return Outcome("traceback", f"exit {code}: {text[-500:]}"), out.getvalue(), text


def guarded(check: Callable[[Any], Outcome], timeout_s: float) -> Callable[[Any], Outcome]:
    """Wrap a probe's check so an exception or a hang inside it is counted, not raised."""

    def run(case: Any) -> Outcome:
        try:
            with time_limit(timeout_s):
                return check(case)
        except _Hang:
            return Outcome("hang", f"> {timeout_s} s")
        except Exception:  # noqa: BLE001
            return Outcome("traceback", traceback.format_exc(limit=-3))

    return run


@dataclass
class Tally:
    name: str
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(KINDS, 0))
    lost: list[float] = field(default_factory=list)
    examples: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def tried(self) -> int:
        return sum(self.counts.values())


def run_probe(probe: Probe, n: int, seed: int) -> Tally:
    tally = Tally(probe.name)
    run = guarded(probe.check, probe.timeout_s)
    t0 = time.perf_counter()
    for i, case in enumerate(probe.cases(seed, n)):
        outcome = run(case)
        tally.counts[outcome.kind] += 1
        if outcome.kind == "ok" and outcome.lost:
            tally.lost.append(outcome.lost)
        detail = outcome.detail
        if len(detail) > 600:  # the start says where, the end what was raised
            detail = f"{detail[:250]} … {detail[-350:]}"
        tally.examples.setdefault(outcome.kind, f"case {i}: {detail}")
    tally.seconds = time.perf_counter() - t0
    return tally


def table(tallies: list[Tally]) -> str:
    head = (
        "| probe | inputs | correct | clean errors | tracebacks | hangs | "
        "silent-wrong | data lost |"
    )
    rows = [head, "|" + "---|" * 8]
    for t in tallies:
        c = t.counts
        lost = f"max {100 * max(t.lost):.1f} %" if t.lost else "0"
        rows.append(
            f"| {t.name} | {t.tried} | {c['ok']} | {c['clean_error']} | {c['traceback']} | "
            f"{c['hang']} | {c['silent_wrong']} | {lost} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("probes", nargs="*", help=f"probe names (default: all of {PROBES})")
    parser.add_argument("--inputs", type=int, default=200, help="inputs per probe")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    names = args.probes or PROBES
    tallies = []
    for name in names:
        module = importlib.import_module(f"tests.fuzz.{name}")
        tally = run_probe(module.PROBE, args.inputs, args.seed)
        tallies.append(tally)
        print(f"{tally.name}: {tally.tried} inputs in {tally.seconds:.1f} s", file=sys.stderr)
        for kind in ("clean_error", "traceback", "hang", "silent_wrong"):
            if tally.counts[kind]:
                print(f"  first {kind}: {tally.examples[kind]}", file=sys.stderr)
    print(table(tallies))
    for name in names:
        probe = importlib.import_module(f"tests.fuzz.{name}").PROBE
        if probe.summary is not None:
            print(probe.summary())
    bad = sum(t.counts[k] for t in tallies for k in ("traceback", "hang", "silent_wrong"))
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())

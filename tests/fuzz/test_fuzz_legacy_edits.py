"""Legacy text logs edited as lab files get edited (see :mod:`tests.fuzz.probe_legacy_edits`):
each edit alone, then a few combinations; none may end in a traceback or a silently wrong import.

The CI form is small (the base log is simulated once, each case is one import of ~8 s of
readings); a campaign: ``python -m tests.fuzz.campaign probe_legacy_edits --inputs 200``.
"""

from __future__ import annotations

from tests.fuzz.campaign import guarded
from tests.fuzz.probe_legacy_edits import EDITS, PROBE, cases

COMBINATIONS = 5


def test_each_lab_edit_of_a_legacy_log_imports_exactly_or_refuses_in_one_line() -> None:
    run = guarded(PROBE.check, PROBE.timeout_s)
    outcomes = [(c.label, run(c)) for c in cases(0, len(EDITS) + COMBINATIONS)]
    bad = [f"{label}: {o.kind}: {o.detail}" for label, o in outcomes if o.kind != "ok"]
    # every edit here leaves a log that can be read: each one imports, none is refused
    assert not bad, bad
    assert {label for label, _ in outcomes[: len(EDITS)]} == set(EDITS)

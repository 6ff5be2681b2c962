"""The text importer under fuzzing (``ci`` profile: a fixed budget; ``long`` for a campaign).

Each example is one generated and mutated text log (see :mod:`tests.fuzz.probe_text_import`):
``joint-calib import`` must refuse it with one line and exit 2, or import exactly what was
written, saying in a note whatever it could not take.
"""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz.campaign import guarded
from tests.fuzz.probe_text_import import MUTATIONS, PROBE, case, cases


@given(st.integers(0, 2**32 - 1))
def test_text_import_reads_what_was_written_or_refuses_in_one_line(seed: int) -> None:
    c = case(seed)
    outcome = guarded(PROBE.check, PROBE.timeout_s)(c)
    assert outcome.kind in ("ok", "clean_error"), f"{c.label}: {outcome.kind}: {outcome.detail}"


def test_every_mutation_on_every_style() -> None:
    """The campaign's first inputs: each mutation once per style, none silently wrong."""
    run = guarded(PROBE.check, PROBE.timeout_s)
    n = 4 * len(MUTATIONS)
    outcomes = [(c.label, run(c)) for c in cases(0, n)]
    assert len(outcomes) == n >= 68
    bad = [
        f"{label}: {o.kind}: {o.detail}"
        for label, o in outcomes
        if o.kind not in ("ok", "clean_error")
    ]
    assert not bad, bad
    # the unmutated logs, and those whose mutation is harmless, import
    for label, o in outcomes:
        if label.endswith(("as written", "header glued to the first row")) or "delimiter" in label:
            assert o.kind == "ok", (label, o.detail)
        if label.endswith(("257 sensor groups", "5000 columns", ": times equal")):
            assert o.kind == "clean_error", (label, o.detail)

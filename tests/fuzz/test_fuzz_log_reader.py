"""The log-reader probe's mutators under hypothesis (the ``ci`` profile's fixed budget).

Each example is one case of ``probe_log_reader``: a sample log damaged by a mutator chosen from
the case number and seed, or a foreign MCAP. It must read to a correct, honestly reported result
or fail with one line; never a traceback, a hang or a silently changed value. A longer campaign:
``pytest tests/fuzz --hypothesis-profile=long`` or ``python -m tests.fuzz.campaign``.
"""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz.campaign import guarded
from tests.fuzz.probe_log_reader import PROBE, mutant


@given(case=st.integers(0, 10**6), seed=st.integers(0, 2**32 - 1))
def test_damaged_and_foreign_logs_read_correctly_or_fail_in_one_line(case: int, seed: int) -> None:
    name, m = mutant(case, seed)
    outcome = guarded(PROBE.check, PROBE.timeout_s)((case, name, m))
    assert outcome.kind in ("ok", "clean_error"), (m.kind, m.detail, outcome.detail)

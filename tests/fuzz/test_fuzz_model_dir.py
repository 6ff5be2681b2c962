"""The model-dir probe under pytest: tampered model directories give one clean line or the
untouched model's results, never a traceback, a hang or other results (hypothesis ``ci`` profile:
a fixed budget; ``--hypothesis-profile=long`` for a campaign). The full table:
``python -m tests.fuzz.campaign probe_model_dir --inputs 220``."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz.campaign import guarded
from tests.fuzz.probe_model_dir import MUTATIONS, PROBE, cases


@given(st.integers(0, 2**31 - 1), st.integers(0, 3 * len(MUTATIONS) - 1))
def test_a_tampered_model_dir_is_refused_in_one_line_or_unchanged(seed, index):
    case = next(c for c in cases(seed, index + 1) if c.index == index)
    outcome = guarded(PROBE.check, PROBE.timeout_s)(case)
    assert outcome.kind in ("ok", "clean_error"), f"{outcome.kind}: {outcome.detail}"


def test_every_mutation_is_refused_on_every_kind():
    # one pass over the whole table (mutation × kind): the deterministic floor under the above
    seen = {}
    for case in cases(0, 3 * len(MUTATIONS)):
        outcome = guarded(PROBE.check, PROBE.timeout_s)(case)
        seen[(case.kind, case.mutation)] = outcome.kind
        assert outcome.kind in ("ok", "clean_error"), f"{outcome.kind}: {outcome.detail}"
    assert len(seen) == 3 * len(MUTATIONS)

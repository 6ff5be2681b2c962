"""The rig loader under fuzzing (``ci`` profile: a fixed budget; ``long`` for a campaign).

Each example is one generated or mutated rig file (see :mod:`tests.fuzz.probe_rig_loader`):
``joint-calib rig`` and ``joint-calib collect --speed max --duration 2`` must both refuse it with
one line and exit 2, or both run it, and the log must hold the rig that ``rig --json`` printed.
"""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz.campaign import guarded
from tests.fuzz.probe_rig_loader import PROBE, case


@given(st.integers(0, 2**32 - 1))
def test_rig_and_collect_agree_on_every_rig_file(seed: int) -> None:
    c = case(seed)
    outcome = guarded(PROBE.check, PROBE.timeout_s)(c)
    assert outcome.kind in ("ok", "clean_error"), f"{c.label}: {outcome.kind}: {outcome.detail}"

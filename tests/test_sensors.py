"""The Hall sensors' facts and the one error-value detector (joint_calib.sensors)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from joint_calib import sensors

PARTS = [(v, mode) for v in sensors.VARIANTS.values() for mode in v.lsb_mT]


def test_datasheet_figures() -> None:
    assert sensors.TLE493D_W2B6.error_value_mT("12bit") == pytest.approx(-266.24)
    # the 8-bit read keeps the top bits of the same 0x800 code: the same field
    assert sensors.TLE493D_W2B6.error_value_mT("8bit") == pytest.approx(-266.24)
    assert sensors.TLV493D_A1B6.step_mT("8bit") == pytest.approx(16 * 0.098, abs=0.01)
    assert sensors.variant("A1B6") is sensors.TLV493D_A1B6


@pytest.mark.parametrize(("part", "mode"), PARTS)
@given(z_sign=st.sampled_from([-1.0, 1.0]), jitter=st.floats(-0.49, 0.49))
def test_error_value_found_within_half_a_step_with_either_z_sign(
    part, mode, z_sign, jitter
) -> None:
    lsb = part.step_mT(mode)
    err = part.error_value_mT(mode)
    field = np.array([err + jitter * lsb, err, z_sign * err])
    assert sensors.error_value_mask(field, lsb, mode)


@pytest.mark.parametrize(("part", "mode"), PARTS)
@given(field=st.lists(st.floats(-150, 150), min_size=3, max_size=3))
def test_real_fields_are_never_the_error_value(part, mode, field) -> None:
    assert not sensors.error_value_mask(np.array(field), part.step_mT(mode), mode)

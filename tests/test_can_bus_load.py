"""CAN frame length and bus load arithmetic."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge import can_bus_load as bl


def test_worst_case_lengths():
    assert bl.frame_bits(0) == 34 + 8 + 13     # SYNC: 55 bits
    assert bl.frame_bits(8) == 98 + 24 + 13    # 8-byte frame: 135 bits


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_exact_length_between_unstuffed_and_worst_case(cob, data):
    exact = bl.frame_bits(len(data), cob, data)
    assert 47 + 8 * len(data) <= exact <= bl.frame_bits(len(data))


def test_all_zero_frame_is_heavily_stuffed():
    assert bl.frame_bits(8, 0, bytes(8)) > bl.frame_bits(8, 0x555, b"\x55" * 8)


def test_epos4_cycle_load_matches_design_range():
    bits = bl.cycle_bits(4, 4.0, 100.0, 10)
    assert 800 <= bits <= 1100  # design.md: about 0.8-1.0 ms of bus time per cycle
    assert bl.load_percent(bits, 4.0) == pytest.approx(bits / 40.0)
    assert bl.load_percent(bits, 2.0) == pytest.approx(2 * bl.load_percent(bits, 4.0), rel=0.02)
    assert bl.max_whole_ms_rate_hz(4, 100.0, 10) == 500.0  # 1 ms does not fit, 2 ms does


def test_bad_length_is_refused():
    with pytest.raises(ValueError, match=r"0\.\.8"):
        bl.frame_bits(9)

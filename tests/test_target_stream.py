"""Streamed targets as the loop's setpoints (controller/loop/target_stream.py): the newest
target is taken once, clamped to the workspace, and timed on the host's clock for the
watchdog and the pause rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.loop.target_stream import FRESH_S, TargetStream


class Source:
    stop_request = None

    def __init__(self) -> None:
        self.target = None

    def latest_target(self):
        return self.target


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_the_newest_target_is_taken_once_clamped_and_timed():
    src, clock = Source(), Clock()
    st = TargetStream(src, workspace_radius_mm=50.0, timeout_s=1.0, first_target_s=5.0,
                      clock=clock)
    assert not st.poll() and not st.started and st.age_s() == math.inf
    np.testing.assert_allclose(st.position_at(0.0), [0.0, 0.0])  # straight until the first
    src.target = (1, 10.0, -20.0, 190.0)
    assert st.poll() and st.started and not st.poll()  # the same sequence is not new
    np.testing.assert_allclose(st.position_at(123.0), [10.0, -20.0])
    assert st.z_mm == 190.0 and st.received == 1 and st.clamped == 0
    src.target = (2, 60.0, 80.0, 0.0)  # 100 mm out: onto the 50 mm circle, same direction
    assert st.poll()
    np.testing.assert_allclose(st.position_at(0.0), [30.0, 40.0])
    assert st.clamped == 1 and st.received == 2
    clock.t += FRESH_S / 2
    assert st.fresh() and not st.timed_out()
    clock.t += FRESH_S  # the sender paused: no points, but not yet the watchdog
    assert not st.fresh() and not st.timed_out()
    clock.t += 1.0
    assert st.timed_out() and st.age_s() == pytest.approx(1.0 + 1.5 * FRESH_S)
    src.target = (3, 0.0, 5.0, 0.0)  # a new one resets both
    assert st.poll() and st.fresh() and not st.timed_out()


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="must be positive"):
        TargetStream(Source(), 0.0, 1.0, 5.0)

"""``tdcr sim`` in its own process: drives over the cross-process bus, tracker on a pty."""

from __future__ import annotations

import numpy as np
import pytest

from controller.rig_config import load_rig
from simulator.sim_process import SimProcess, rig_on_sim


@pytest.fixture(scope="module")
def rig():
    return load_rig()


def _run(drives, client, targets, ticks, ramp_ticks=1):
    """Tick the drives towards ``targets`` (a linear ramp over ``ramp_ticks``; lockstep: each
    tick is one cycle of simulated time); return the newest tracker frame."""
    frame = None
    start = drives.position_mm.copy()
    for k in range(ticks):
        a = min(1.0, (k + 1) / ramp_ticks)
        drives.tick(start + a * (targets - start))
        assert drives.wait_for_tpdos(2.0)
        if k % 5 == 0:
            client.request("BX")
            client.wait_reply()  # lockstep: the frame of this tick, whatever the machine's load
        s = client.poll()
        if s is not None:
            frame = s.reply.handles[0]
    return frame


def test_lockstep_sim_follows_targets_and_tracks_the_tip(rig):
    with SimProcess("--lockstep") as sp:
        with rig_on_sim(sp, rig) as (drives, client, _):
            assert drives.all_enabled
            zero = np.zeros(4)
            f0 = _run(drives, client, zero, 60)
            assert f0 is not None and not f0.missing
            # pull tendon 1, release tendon 3: the modules get there, the marker moves
            targets = np.array([3.0, 0.0, -3.0, 0.0])
            f1 = _run(drives, client, targets, 150, ramp_ticks=100)  # 0.6 s at 250 Hz
            assert np.allclose(drives.position_mm, targets, atol=2e-3)
            assert f1 is not None and not f1.missing
            moved = np.linalg.norm(np.asarray(f1.position_mm) - np.asarray(f0.position_mm))
            assert moved > 10.0
            # frames count at 60 Hz of simulated time: 150 cycles of 4 ms = 36 frames
            assert 25 <= f1.frame_number - f0.frame_number <= 40
            assert not drives.safe_state, drives.safe_reason
            drives.shutdown()
    assert "STOPPED" in sp.stderr_text

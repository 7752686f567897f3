"""The tip's pose relative to a reference tool (controller/loop/tool_pose.py) and how a tracking
reply's tools are bound to their ROMs: by port handle, never by reply order."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from controller.loop.tool_pose import ToolFrames, ToolRead, relative_pose
from firmware_bridge.ndi.protocol import HandleState, HandleStatus, TrackingReply
from firmware_bridge.ndi.tools import (
    PLACEHOLDER_KEYWORD,
    REFERENCE_ROM_NAME,
    ToolHandles,
    default_reference_rom_path,
    reference_rom_source,
)
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes


def _wxyz(r: Rotation) -> np.ndarray:
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z])


def _rot(q) -> Rotation:
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def test_relative_pose_is_the_tip_in_the_reference_frame():
    rng = np.random.default_rng(3)
    p, q = np.empty(3), np.empty(4)
    for _ in range(200):
        r_ref, r_tip = Rotation.random(random_state=rng), Rotation.random(random_state=rng)
        t_ref, t_tip = rng.normal(0, 500, 3), rng.normal(0, 500, 3)
        relative_pose(t_tip, _wxyz(r_tip), t_ref, _wxyz(r_ref), p, q)
        assert np.allclose(p, r_ref.inv().apply(t_tip - t_ref), atol=1e-9)
        assert q[0] >= 0 and math.isclose(float(np.linalg.norm(q)), 1.0, rel_tol=1e-12)
        assert (_rot(q).inv() * (r_ref.inv() * r_tip)).magnitude() < 1e-9


def test_a_moved_camera_cancels_out():
    """Both tools seen through a camera moved by 50 mm and 5 deg (any rigid motion of T): the
    relative pose does not change."""
    rng = np.random.default_rng(4)
    r_ref, r_tip = Rotation.random(random_state=rng), Rotation.random(random_state=rng)
    t_ref, t_tip = np.array([-60.0, 40.0, -1240.0]), np.array([30.0, -30.0, -990.0])
    move = Rotation.from_euler("z", -5, degrees=True)
    shift = np.array([-50.0, 0.0, 0.0])
    before_p, before_q, after_p, after_q = np.empty(3), np.empty(4), np.empty(3), np.empty(4)
    relative_pose(t_tip, _wxyz(r_tip), t_ref, _wxyz(r_ref), before_p, before_q)
    relative_pose(move.apply(t_tip) + shift, _wxyz(move * r_tip), move.apply(t_ref) + shift,
                  _wxyz(move * r_ref), after_p, after_q)
    assert np.linalg.norm(move.apply(t_tip) + shift - t_tip) > 45.0  # the tip moved in T
    assert np.allclose(before_p, after_p, atol=1e-9) and np.allclose(before_q, after_q,
                                                                     atol=1e-12)


def test_a_reference_without_rotation_gives_nan():
    p, q = np.zeros(3), np.zeros(4)
    relative_pose((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0),
                  p, q)
    assert np.all(np.isnan(p)) and np.all(np.isnan(q))


def _valid(handle: int, p, q=(1.0, 0.0, 0.0, 0.0), frame: int = 100) -> HandleState:
    return HandleState(handle, HandleStatus.VALID, tuple(q), tuple(p), 0.1, 0x31, frame)


def _missing(handle: int, frame: int = 100) -> HandleState:
    return HandleState(handle, HandleStatus.MISSING, port_status=0x31, frame_number=frame)


TIP_T = (30.0, -30.0, -990.0)
REF_T = (-60.0, 40.0, -1240.0)


@pytest.mark.parametrize("order", [(1, 2, 3), (3, 1, 2), (2, 3, 1)])
def test_tools_are_read_by_their_handles_in_any_reply_order(order):
    """A pointer on handle 1, the reference on 0x0B, the tip on 0x0C: the reply's order is the
    tracker's, and the tools are found by handle whatever it is."""
    states = {1: _valid(1, (200.0, 0.0, -1000.0)), 2: _valid(0x0B, REF_T),
              3: _valid(0x0C, TIP_T)}
    reply = TrackingReply(tuple(states[i] for i in order))
    tf = ToolFrames(ToolHandles(tip=0x0C, reference=0x0B))
    assert tf.read(reply) is ToolRead.OK and tf.frame == "reference"
    assert np.allclose(tf.position, np.subtract(TIP_T, REF_T))
    assert np.allclose(tf.quaternion, [1.0, 0.0, 0.0, 0.0])
    assert tf.tip.handle == 0x0C and tf.reference.handle == 0x0B and tf.frame_number == 100
    plain = ToolFrames(ToolHandles(tip=0x0C))  # no reference: the tip in T
    assert plain.read(reply) is ToolRead.OK and plain.frame == "tracker"
    assert np.allclose(plain.position, TIP_T)


def test_a_hidden_reference_is_a_missing_frame():
    tf = ToolFrames(ToolHandles(tip=2, reference=3))
    assert tf.read(TrackingReply((_valid(2, TIP_T, frame=7), _missing(3, 7)))) \
        is ToolRead.REFERENCE_MISSING
    assert tf.frame_number == 7 and tf.reference_missing == 1
    # a reply that does not list the reference: missing too
    assert tf.read(TrackingReply((_valid(2, TIP_T, frame=8),))) is ToolRead.REFERENCE_MISSING
    assert tf.read(TrackingReply((_missing(2, 9), _valid(3, REF_T, frame=9)))) \
        is ToolRead.TIP_MISSING
    assert tf.frame_number == 9 and tf.reference_missing == 2
    assert tf.read(TrackingReply((_valid(3, REF_T),))) is ToolRead.NOT_LISTED


def test_without_handles_the_first_tool_is_the_tip():
    tf = ToolFrames(None)
    assert tf.read(TrackingReply((_valid(5, TIP_T), _valid(6, REF_T)))) is ToolRead.OK
    assert np.allclose(tf.position, TIP_T) and tf.frame == "tracker"
    assert tf.read(TrackingReply(())) is ToolRead.NOT_LISTED


def test_tool_handles_and_rom_settings():
    with pytest.raises(ValueError, match="share port handle"):
        ToolHandles(tip=2, reference=2)
    assert ToolHandles(2).frame == "tracker" and ToolHandles(2, 3).frame == "reference"
    assert reference_rom_source("") is None and reference_rom_source("  ") is None
    assert reference_rom_source(PLACEHOLDER_KEYWORD) == default_reference_rom_path()
    assert reference_rom_source("/lab/ref.rom") == "/lab/ref.rom"
    with open(default_reference_rom_path(), "rb") as f:
        data = f.read()
    assert data.startswith(REFERENCE_ROM_NAME) and len(data) == 128
    assert len(REFERENCE_ROM_NAME) == 32  # the ROM's name field (roms/README.md)


def test_reading_a_reply_allocates_nothing():
    reply = TrackingReply((_valid(1, (200.0, 0.0, -1000.0)), _valid(0x0B, REF_T,
                                                                     (0.9, 0.1, 0.3, 0.3)),
                           _valid(0x0C, TIP_T, (0.7, 0.1, 0.7, 0.1))))
    tf = ToolFrames(ToolHandles(tip=0x0C, reference=0x0B))

    def tick() -> None:
        tf.read(reply)

    growth, peak = tick_alloc_bytes(tick)
    assert tf.read(reply) is ToolRead.OK
    assert growth <= 64 and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)

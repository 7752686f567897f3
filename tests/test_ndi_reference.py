"""The reference tool on the emulated tracker: both tools tracked, each bound to its ROM by the
port handle PHRQ gave it (in whatever order the tracker lists them), the camera moved and the
reference hidden by ``tdcr sim``'s commands (docs/ndi.md, docs/deploy.md)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from controller.loop.tool_pose import ToolFrames, ToolRead
from controller.rig_config import load_rig
from firmware_bridge.ndi.client import connect_from_rig
from simulator.ndi_emulator import CircleSource, NdiEmulator
from simulator.sim_process import SimProcess, rig_on_sim


def _with_reference(rig, rom: str = "placeholder"):
    return dataclasses.replace(rig, tracker=dataclasses.replace(rig.tracker, reference_rom=rom))


@pytest.fixture(scope="module")
def ref_rig():
    return _with_reference(load_rig())


@pytest.mark.parametrize("order", ["ascending", "descending"])
@pytest.mark.parametrize("mode", ["BX", "TX"])
def test_each_rom_is_bound_to_its_own_handle(ref_rig, order, mode):
    """A pointer wired on handle 1, then the tip's and the reference's ROMs: handed out upwards
    (tip 2, reference 3) or downwards (tip 12, reference 11: the reply lists the reference
    before the tip); the tip is read relative to the reference either way."""
    emu = NdiEmulator(CircleSource(reference_mm=(120.0, -80.0, -1000.0)),
                      second_tool_mm=(1.0, 2.0, -900.0))
    emu.state.handle_order = order
    path = emu.start()
    try:
        client, tools = connect_from_rig(ref_rig, port=path)
        try:
            reply = client.read_frame(mode).reply
            listed = [h.handle for h in reply.handles]
            assert tools.reference is not None and tools.frame == "reference"
            if order == "ascending":
                assert (tools.tip, tools.reference) == (2, 3) and listed == [1, 2, 3]
            else:
                assert (tools.tip, tools.reference) == (12, 11) and listed == [1, 11, 12]
            tf = ToolFrames(tools)
            assert tf.read(reply) is ToolRead.OK
            tip = np.asarray(reply.handle(tools.tip).position_mm)
            ref = np.asarray(reply.handle(tools.reference).position_mm)
            assert np.allclose(ref, (120.0, -80.0, -1000.0), atol=0.01)
            assert np.allclose(tf.position, tip - ref, atol=0.02)  # the reference is not turned
            assert not np.allclose(tip, (1.0, 2.0, -900.0), atol=1.0)  # not the pointer's
            client.stop_tracking()
        finally:
            client.close()
    finally:
        emu.close()


def test_a_source_without_a_reference_reports_it_missing(ref_rig):
    emu = NdiEmulator(CircleSource(reference_mm=None))
    path = emu.start()
    try:
        client, tools = connect_from_rig(ref_rig, port=path)
        try:
            reply = client.read_frame("BX").reply
            assert reply.handle(tools.reference).missing
            assert not reply.handle(tools.tip).missing
            assert ToolFrames(tools).read(reply) is ToolRead.REFERENCE_MISSING
        finally:
            client.close()
    finally:
        emu.close()


def test_an_unreadable_reference_rom_is_named(tmp_path):
    emu = NdiEmulator(CircleSource())
    path = emu.start()
    try:
        rig = _with_reference(load_rig(), str(tmp_path / "nowhere.rom"))
        with pytest.raises(OSError, match=r"reference tool's ROM .*\[tracker\] reference_rom"):
            connect_from_rig(rig, port=path)
    finally:
        emu.close()


def _frames(drives, client, tf: ToolFrames, ticks: int) -> list[tuple[ToolRead, np.ndarray,
                                                                       np.ndarray]]:
    """Tick the lockstep rig (one cycle each), a tracking request per tick; per new frame:
    what was read, the tip relative to the reference, the tip marker in T."""
    out = []
    last = None
    for _ in range(ticks):
        drives.tick(None)
        assert drives.wait_for_tpdos(2.0)
        client.request("BX")
        client.wait_reply()
        s = client.poll()
        if s is None:
            continue
        seen = tf.read(s.reply)
        if tf.frame_number == last:
            continue
        last = tf.frame_number
        tip = tf.tip.position_mm if tf.tip is not None and not tf.tip.missing else (np.nan,) * 3
        out.append((seen, tf.position.copy(), np.asarray(tip, dtype=float)))
    return out


def test_tdcr_sim_tracks_both_tools_and_moves_its_camera(ref_rig):
    """``tdcr sim --second-tool`` (a pointer on handle 1) with the reference ROM loaded: the
    tip relative to the reference is the hidden truth's; ``camera 50 0 0 5`` moves the tip in T
    by ~50 mm and its pose relative to the reference not at all (within the noise);
    ``hide-ref`` makes frames whose reference is missing while the tip is seen."""
    pt = ref_rig.plant.tracker
    with SimProcess("--lockstep", "--second-tool") as sp, \
            rig_on_sim(sp, ref_rig, shutdown=True) as (drives, client, tools):
        assert (tools.tip, tools.reference) == (2, 3)
        tf = ToolFrames(tools)
        before = _frames(drives, client, tf, 120)  # 0.48 s: ~29 frames
        assert len(before) >= 25 and all(r is ToolRead.OK for r, _, _ in before)
        rel0 = np.mean([p for _, p, _ in before], axis=0)
        tip0 = np.mean([t for _, _, t in before], axis=0)
        # the robot stands straight at its zero: the tip marker relative to the reference is
        # R_BR^T (marker_B - t_BR), the marker 11.2 mm above the tip at (0, 0, ~199.4)
        R_BR = Rotation.from_rotvec(pt.reference_in_base_rotvec).as_matrix()
        marker_B = np.array([pt.marker_offset_mm[0], pt.marker_offset_mm[1],
                             ref_rig.robot.length_mm + pt.marker_offset_mm[2]])
        want = R_BR.T @ (marker_B - np.asarray(pt.reference_in_base_mm))
        assert np.linalg.norm(rel0 - want) < 2.0, (rel0, want)
        assert sp.command("camera 50 0 0 5") == "OK camera 50 0 0 5"
        _frames(drives, client, tf, 10)  # the frames sampled before the move
        after = _frames(drives, client, tf, 120)
        assert all(r is ToolRead.OK for r, _, _ in after)
        rel1 = np.mean([p for _, p, _ in after], axis=0)
        tip1 = np.mean([t for _, _, t in after], axis=0)
        assert np.linalg.norm(tip1 - tip0) > 45.0  # the camera moved
        assert np.linalg.norm(rel1 - rel0) < 0.3, (rel0, rel1)  # the robot's frame did not
        assert sp.command("hide-ref 0.2") == "OK hide-ref 0.2"
        hidden = _frames(drives, client, tf, 60)
        kinds = [r for r, _, _ in hidden]
        assert kinds.count(ToolRead.REFERENCE_MISSING) >= 8, kinds
        assert all(np.isfinite(t).all() for r, _, t in hidden if r is ToolRead.REFERENCE_MISSING)
        assert kinds[-1] is ToolRead.OK  # back after 0.2 s
        assert sp.command("camera 1 2").startswith("ERR camera")


def test_the_doctor_checks_the_reference_rom(tmp_path):
    from tdcr.doctor_checks import MISSING, OK, reference_checks

    rig = load_rig()
    assert reference_checks(rig) == []  # no reference: nothing to check
    (c,) = reference_checks(_with_reference(rig))
    assert c.name == "tracker.reference_rom" and c.status == OK
    (c,) = reference_checks(_with_reference(rig, str(tmp_path / "nowhere.rom")))
    assert c.status == MISSING and c.required and "does not exist" in c.detail
    big = tmp_path / "big.rom"
    big.write_bytes(b"\x01" * 1025)
    (c,) = reference_checks(_with_reference(rig, str(big)))
    assert c.status == MISSING and "1025 bytes" in c.detail

"""Independent clients against the emulated tracker: ndicapi (PyPI ``ndicapi``, module ndicapy)
on the pty and over TCP (as a Vega), and scikit-surgerynditracker. The emulator runs in its own
process (ndicapi holds the GIL)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from firmware_bridge.ndi import default_rom_path
from firmware_bridge.ndi.client import NdiClient
from simulator.ndi_emulator import EmulatorProcess

ndicapy = pytest.importorskip("ndicapy", reason="PyPI package ndicapi is not installed")

RADIUS_MM = 50.0
EMULATOR_ARGS = ("--radius-mm", str(RADIUS_MM), "--hide-period-s", "0.5", "--hide-s", "0.15")


def _check(device, what: str) -> None:
    err = ndicapy.ndiGetError(device)
    assert err == ndicapy.NDI_OKAY, f"{what}: {ndicapy.ndiErrorString(err)}"


def test_ndicapi_probes_initialises_loads_a_rom_and_streams_bx_and_tx():
    with EmulatorProcess(*EMULATOR_ARGS) as emu:
        assert ndicapy.ndiProbe(emu.path) == ndicapy.NDI_OKAY
        device = ndicapy.ndiOpen(emu.path)
        assert device
        try:
            ndicapy.ndiCommand(device, "INIT:")
            _check(device, "INIT")
            ndicapy.ndiCommand(device, f"COMM:{ndicapy.NDI_115200:d}{ndicapy.NDI_8N1:03d}"
                                       f"{ndicapy.NDI_NOHANDSHAKE:d}")
            _check(device, "COMM")
            assert "Freeze Tag:" in ndicapy.ndiVER(device, 0)
            ndicapy.ndiCommand(device, "PHRQ:*********1****")
            handle = ndicapy.ndiGetPHRQHandle(device)
            assert ndicapy.ndiPVWRFromFile(device, handle, default_rom_path()) == 0
            ndicapy.ndiCommand(device, f"PINIT:{handle:02X}")
            _check(device, "PINIT")
            ndicapy.ndiCommand(device, f"PENA:{handle:02X}D")
            _check(device, "PENA")
            ndicapy.ndiCommand(device, "PHSR:04")
            assert ndicapy.ndiGetPHSRNumberOfHandles(device) == 1
            assert ndicapy.ndiGetPHSRHandle(device, 0) == handle
            ndicapy.ndiCommand(device, "TSTART:")
            _check(device, "TSTART")
            hb = bytes([handle])
            for mode in ("BX", "TX"):
                frames, missing, valid = [], 0, []
                deadline = time.monotonic() + 3.0
                while (len(valid) < 10 or not missing) and time.monotonic() < deadline:
                    ndicapy.ndiCommand(device, f"{mode}:0801")
                    _check(device, mode)
                    get_frame = ndicapy.ndiGetBXFrame if mode == "BX" else ndicapy.ndiGetTXFrame
                    get_xf = (ndicapy.ndiGetBXTransform if mode == "BX"
                              else ndicapy.ndiGetTXTransform)
                    frames.append(get_frame(device, hb))
                    xf = get_xf(device, hb)
                    if xf == "MISSING":
                        missing += 1
                    else:
                        valid.append(xf)
                    time.sleep(0.02)
                assert missing > 0 and len(valid) >= 10, mode
                assert frames == sorted(frames) and frames[-1] > frames[0]
                for q0, qx, qy, qz, tx, ty, tz, _err in valid:
                    assert math.hypot(tx, ty) == pytest.approx(RADIUS_MM, abs=0.02)
                    assert tz == pytest.approx(-1000.0, abs=0.01)
                    assert math.sqrt(q0 * q0 + qx * qx + qy * qy + qz * qz) == \
                        pytest.approx(1.0, abs=2e-4)
            ndicapy.ndiCommand(device, "TSTOP:")
            _check(device, "TSTOP")
        finally:
            ndicapy.ndiClose(device)


def test_ndicapi_probe_resets_a_tracker_left_at_another_baud():
    """After a session at 115200 the next probe's INIT at 9600 fails; ndicapi then sends a
    break and expects RESETBE6F, which the emulator must recognise without a real break."""
    with EmulatorProcess() as emu:
        with NdiClient(emu.path) as client:  # pyserial leaves the pty at 115200 on close
            client.connect(115200)
        assert ndicapy.ndiProbe(emu.path) == ndicapy.NDI_OKAY
    counters = emu.counters()
    assert counters["garbled"] >= 1 and counters["breaks"] == 1


def test_ndicapi_over_tcp_as_a_vega():
    """ndicapi's network client (``ndiOpenNetwork``, what scikit-surgerynditracker's ``vega``
    tracker type uses) against the emulator's TCP side: INIT without COMM, a ROM, BX and TX."""
    with EmulatorProcess(*EMULATOR_ARGS, "--tcp", "0") as emu:
        host, port = emu.tcp.removeprefix("tcp://").rsplit(":", 1)
        device = ndicapy.ndiOpenNetwork(host, int(port))
        assert device
        try:
            ndicapy.ndiCommand(device, "INIT:")
            _check(device, "INIT")
            assert "Freeze Tag:" in ndicapy.ndiVER(device, 0)
            ndicapy.ndiCommand(device, "PHRQ:*********1****")
            handle = ndicapy.ndiGetPHRQHandle(device)
            assert ndicapy.ndiPVWRFromFile(device, handle, default_rom_path()) == 0
            for cmd in (f"PINIT:{handle:02X}", f"PENA:{handle:02X}D", "TSTART:"):
                ndicapy.ndiCommand(device, cmd)
                _check(device, cmd)
            hb = bytes([handle])
            for mode, get_frame, get_xf in (
                    ("BX", ndicapy.ndiGetBXFrame, ndicapy.ndiGetBXTransform),
                    ("TX", ndicapy.ndiGetTXFrame, ndicapy.ndiGetTXTransform)):
                frames, valid = [], []
                deadline = time.monotonic() + 3.0
                while len(valid) < 5 and time.monotonic() < deadline:
                    ndicapy.ndiCommand(device, f"{mode}:0801")
                    _check(device, mode)
                    frames.append(get_frame(device, hb))
                    xf = get_xf(device, hb)
                    if xf != "MISSING":
                        valid.append(xf)
                    time.sleep(0.02)
                assert len(valid) >= 5 and frames == sorted(frames), mode
                for xf in valid:
                    assert math.hypot(xf[4], xf[5]) == pytest.approx(RADIUS_MM, abs=0.02)
            ndicapy.ndiCommand(device, "TSTOP:")
            _check(device, "TSTOP")
        finally:
            ndicapy.ndiCloseNetwork(device)
    assert emu.counters()["tcp_connections"] == 1


@pytest.mark.parametrize("freeze_tag,expect", [("Polaris Vicra Rev 006.002", "BX:0801"),
                                               ("Polaris Spectra Rev 007", "TX:0801")])
def test_scikit_surgery_tracker_streams_frames(freeze_tag, expect):
    nditracker = pytest.importorskip("sksurgerynditracker.nditracker",
                                     reason="scikit-surgerynditracker is not installed")
    with EmulatorProcess(*EMULATOR_ARGS, "--freeze-tag", freeze_tag) as emu:
        tracker = nditracker.NDITracker({"tracker type": "polaris", "serial port": emu.path,
                                         "romfiles": [default_rom_path()],
                                         "use quaternions": True})
        try:
            assert tracker._capture_string == expect  # picked from our VER freeze tag
            tracker.start_tracking()
            frames, valid, missing = [], [], 0
            deadline = time.monotonic() + 3.0
            while (len(valid) < 10 or not missing) and time.monotonic() < deadline:
                handles, _stamps, frame_numbers, tracking, quality = tracker.get_frame()
                assert len(handles) == 1
                frames.append(frame_numbers[0])
                row = np.asarray(tracking[0]).ravel()
                if np.isnan(row).any():
                    missing += 1
                else:
                    valid.append(row)
                    assert quality[0] == pytest.approx(0.12, abs=1e-3)
                time.sleep(0.02)
            assert missing > 0 and len(valid) >= 10
            assert frames == sorted(frames) and frames[-1] > frames[0]
            for row in valid:
                assert math.hypot(row[4], row[5]) == pytest.approx(RADIUS_MM, abs=0.02)
            tracker.stop_tracking()
        finally:
            tracker.close()

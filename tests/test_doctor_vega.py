"""``tdcr doctor`` with the tracker over TCP (an NDI Vega, ``[tracker] port = "tcp://..."``),
and its tool ROM check: the placeholder ROM is refused on a real tracker, told from the
emulated one by its VER reply."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import socket

import pytest

from controller.rig_config import default_rig_path
from firmware_bridge.ndi import default_rom_path
from firmware_bridge.ndi.protocol import encode_text_reply
from simulator.ndi_emulator import NdiEmulator
from simulator.sim_process import SimProcess
from tdcr import doctor
from tdcr.doctor_checks import COMMANDS, OK, rom_check, tracker_checks

RIG_PATH = "my_rig.toml"
#: what a real tracker's VER says (shaped as NDI's; no emulator mark)
VEGA_VER = ("Polaris Vega Control Firmware\nNDI S/N: P9-01234\nCharacterization Date: 03/04/22\n"
            "Freeze Tag: Polaris Vega 008.002\nFreeze Date: 03/04/22\n")


def _by_name(checks) -> dict:
    return {c["name"] if isinstance(c, dict) else c.name: c for c in checks}


@contextlib.contextmanager
def _vega(ver: str | None = VEGA_VER):
    """The emulated tracker served over TCP from a thread; ``ver``: what its VER answers
    (a real tracker's reply by default)."""
    emu = NdiEmulator(tcp_port=0)
    if ver is not None:
        emu.state._cmd_ver = lambda args: encode_text_reply(ver)
    emu.start()
    try:
        yield emu
    finally:
        emu.close()


def _tracker(rig, **kw):
    return dataclasses.replace(rig, tracker=dataclasses.replace(rig.tracker, **kw))


def test_the_emulated_rig_over_tcp_has_everything_required(tmp_path, capsys):
    with SimProcess("--lockstep") as sp:
        text = default_rig_path().read_text()
        text = text.replace('interface = "socketcan"', 'interface = "remote"')
        text = text.replace('channel = "can0"', f'channel = "{sp.bus}"')
        text = text.replace('port = "/dev/ttyUSB0"', f'port = "{sp.tcp}"')
        rig_file = tmp_path / "vega_rig.toml"
        rig_file.write_text(text)
        status = doctor.main(["--rig", str(rig_file), "--json", "-"])
        doc = json.loads(capsys.readouterr().out)
    checks = _by_name(doc["checks"])
    assert status == 0 and doc["ready"], [c for c in doc["checks"] if c["status"] != OK]
    assert checks["tracker.port"]["status"] == OK
    assert checks["tracker.port"]["detail"] == f"{sp.tcp} takes TCP connections"
    assert "INIT OKAY" in checks["tracker.answers"]["detail"]
    rom = checks["tracker.rom"]  # the placeholder, and the tracker says it is the emulator
    assert rom["status"] == OK and "placeholder" in rom["detail"] and "emulated" in rom["detail"]


def test_a_tcp_port_nobody_listens_on_is_missing(rig):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        url = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    checks = _by_name(tracker_checks(_tracker(rig, port=url), RIG_PATH))
    c = checks["tracker.port"]
    assert c.blocking and "tracker.answers" not in checks
    assert c.detail == f"tracker at {url}: connection refused (is the Vega on and at that " \
                       "address?)"
    assert c.commands == (COMMANDS["sim_tcp"],)  # on this machine: the emulated Vega
    (c,) = tracker_checks(_tracker(rig, port="tcp://10.1.2.3:8765"), RIG_PATH, probe=False)
    assert c.status == OK and "not contacted" in c.detail  # --offline contacts nothing
    (c,) = tracker_checks(rig, RIG_PATH, port="tcp://vega:x", probe=False)
    assert c.blocking and "bad port" in c.detail and "tcp://ADDRESS:8765" in c.fix


def test_the_placeholder_rom_is_refused_on_a_real_tracker(rig, tmp_path):
    real_rom = tmp_path / "8700339.rom"
    real_rom.write_bytes(b"NDI\x00" + bytes(range(200)))  # any tool definition but ours
    with _vega() as emu:
        for tool_rom in ("", default_rom_path()):  # no tool_rom set, or the shipped file
            checks = _by_name(tracker_checks(_tracker(rig, port=emu.tcp_url, tool_rom=tool_rom),
                                             RIG_PATH))
            assert checks["tracker.answers"].status == OK
            c = checks["tracker.rom"]
            assert c.blocking and "real NDI one (Polaris Vega 008.002)" in c.detail, c
            assert "placeholder" in c.detail
            assert "manufacturer" in c.fix and "6D Architect" in c.fix
            assert '[tracker] tool_rom = "/path/to/tool.rom"' in c.fix
        checks = _by_name(tracker_checks(_tracker(rig, port=emu.tcp_url,
                                                  tool_rom=str(real_rom)), RIG_PATH))
    c = checks["tracker.rom"]
    assert c.status == OK and "8700339.rom" in c.detail and "Polaris Vega" in c.detail


def test_rom_check_tells_the_emulator_by_its_ver_reply():
    with _vega(ver=None) as emu:  # the emulator's own VER
        assert rom_check("", emu.state._cmd_ver("").decode()).status == OK
    assert rom_check("", VEGA_VER).blocking
    assert rom_check(default_rom_path(), "Polaris Spectra Control Firmware\n").blocking


@pytest.mark.parametrize("size", [0, 1025])
def test_a_rom_file_of_the_wrong_size_is_missing(rig, tmp_path, size):
    rom = tmp_path / "tool.rom"
    rom.write_bytes(b"\x01" * size)
    checks = _by_name(tracker_checks(_tracker(rig, tool_rom=str(rom)), RIG_PATH, probe=False))
    c = checks["tracker.rom"]
    assert c.blocking and f"holds {size} bytes" in c.detail and "manufacturer" in c.fix

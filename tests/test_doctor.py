"""``tdcr doctor``: on this machine (no CAN, no tracker) it says what is missing and how to fix it,
exit status 1; against the emulated rig (``tdcr sim``) everything required is there, exit 0.
The CAN, tracker, CPU and kernel checks are also run on small fake sysfs trees."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest

from controller.rig_config import BusConfig, TrackerConfig, default_rig_path
from firmware_bridge.transport import _socketcan_kernel_support, serve_remote_in_thread
from simulator.sim_process import SimProcess
from tdcr import doctor, doctor_checks
from tdcr.doctor_checks import (
    COMMANDS,
    DEGRADED,
    MISSING,
    OK,
    can_checks,
    can_setup,
    cpu_checks,
    drive_checks,
    frames_per_cycle,
    kernel_checks,
    parse_cpu_list,
    parse_ip_details,
    tracker_checks,
)

RIG_PATH = "my_rig.toml"


def _by_name(checks) -> dict:
    return {c["name"] if isinstance(c, dict) else c.name: c for c in checks}


def _rig_file(tmp_path: Path, bus: str, port: str) -> Path:
    text = default_rig_path().read_text()
    text = text.replace('interface = "socketcan"', 'interface = "remote"')
    text = text.replace('channel = "can0"', f'channel = "{bus}"')
    text = text.replace('port = "/dev/ttyUSB0"', f'port = "{port}"')
    path = tmp_path / "sim_rig.toml"
    path.write_text(text)
    return path


# ------------------------------------------------------------------------- this machine


def test_this_machine_has_no_can_and_says_how_to_fix_it(capsys):
    status = doctor.main(["--json", "-"])
    doc = json.loads(capsys.readouterr().out)
    assert status == 1 and doc["ready"] is False
    checks = _by_name(doc["checks"])
    rig_path = str(default_rig_path())
    if _socketcan_kernel_support() is not None:
        can = checks["can.kernel"]
        assert "no SocketCAN" in can["detail"]
        assert can["commands"] == [COMMANDS["can_modules"]]
    else:  # a kernel with CAN but no can0
        can = checks["can.interface"]
        assert can["commands"] == [COMMANDS["can_up"].format(rig=rig_path)]
    assert can["status"] == MISSING and can["required"]
    assert checks["drives"]["status"] == MISSING  # not tried without a bus
    if not os.path.exists("/dev/ttyUSB0"):
        port = checks["tracker.port"]
        assert port["status"] == MISSING and "/dev/ttyUSB0 does not exist" in port["detail"]
        assert COMMANDS["udev"] in port["commands"]
    for name in ("rt.sched_fifo", "rt.memlock", "kernel.preempt_rt", "cpu.governor",
                 "cpu.isolated", "torch.threads"):
        assert checks[name]["status"] in (OK, DEGRADED), name
        assert not checks[name]["required"]


def test_table_output_names_the_missing_parts(capsys, tmp_path):
    out_json = tmp_path / "doctor.json"
    assert doctor.main(["--offline", "--json", str(out_json)]) == 1
    text = capsys.readouterr().out
    assert "not ready" in text and "missing" in text
    doc = json.loads(out_json.read_text())
    assert "drives" not in _by_name(doc["checks"])  # --offline talks to no device
    assert not list(tmp_path.glob(".*.tmp"))


# ------------------------------------------------------------------------ emulated rig


def test_the_emulated_rig_has_everything_required(tmp_path, capsys):
    link = tmp_path / "tdcr-tracker"
    with SimProcess("--lockstep", "--pty-link", str(link)) as sp:
        rig_file = _rig_file(tmp_path, sp.bus, str(link))
        status = doctor.main(["--rig", str(rig_file), "--json", "-"])
        doc = json.loads(capsys.readouterr().out)
    checks = _by_name(doc["checks"])
    assert status == 0 and doc["ready"], [c for c in doc["checks"] if c["status"] != OK]
    assert checks["can.bus"]["status"] == OK and "emulated rig" in checks["can.bus"]["detail"]
    for tendon in range(1, 5):
        d = checks[f"drive.{tendon}"]
        assert d["status"] == OK and "vendor 0xFB" in d["detail"], d
    assert checks["tracker.port"]["status"] == OK
    assert checks["tracker.answers"]["status"] == OK
    assert "INIT OKAY" in checks["tracker.answers"]["detail"]
    assert not any(c["status"] == MISSING for c in doc["checks"])


def test_drives_that_do_not_answer_are_missing(rig):
    server, url = serve_remote_in_thread()
    try:
        r = dataclasses.replace(rig, bus=BusConfig(interface="remote", channel=url))
        assert _by_name(can_checks(r, RIG_PATH))["can.bus"].status == OK
        checks = drive_checks(r, RIG_PATH, sdo_timeout_s=0.1)
    finally:
        server.shutdown()
    assert [c.name for c in checks] == ["drive.1", "drive.2", "drive.3", "drive.4"]
    assert all(c.blocking and "No SDO response" in c.detail for c in checks), checks
    assert "node id" in checks[0].fix


def test_remote_and_virtual_buses_say_what_they_are(rig):
    r = dataclasses.replace(rig, bus=BusConfig(interface="remote",
                                               channel="remote://127.0.0.1:1"))
    (c,) = can_checks(r, RIG_PATH)
    assert c.blocking and "nothing answers" in c.detail
    assert c.commands == (COMMANDS["sim"],)
    r = dataclasses.replace(rig, bus=BusConfig(interface="virtual", channel="x"))
    (c,) = can_checks(r, RIG_PATH)
    assert c.blocking and "unit tests only" in c.detail


def test_print_can_setup_and_bad_input(capsys, tmp_path):
    assert doctor.main(["--print-can-setup"]) == 0
    assert capsys.readouterr().out.split() == ["CHANNEL=can0", "KIND=can", "BITRATE=1000000",
                                               "TXQUEUELEN=24"]
    remote = _rig_file(tmp_path, "remote://127.0.0.1:5", "/dev/null")
    assert doctor.main(["--print-can-setup", "--rig", str(remote)]) == 2
    assert "only a socketcan bus" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nrate_hz = 5000.0\n")
    assert doctor.main(["--rig", str(bad)]) == 2
    assert "loop.rate_hz" in capsys.readouterr().err


# --------------------------------------------------------------------- CAN on fake sysfs


def _fake_if(root: Path, name: str, up: bool, qlen: int) -> Path:
    d = root / name
    d.mkdir(parents=True)
    (d / "flags").write_text("0x1003\n" if up else "0x1002\n")
    (d / "tx_queue_len").write_text(f"{qlen}\n")
    return root


def _can(rig, root, details):
    return _by_name(can_checks(rig, RIG_PATH, sysfs=root, details=details, probe_kernel=False))


def test_can_interface_states(rig, tmp_path):
    good = {"bitrate": 1_000_000, "state": "ERROR-ACTIVE"}
    checks = _can(rig, tmp_path / "none", good)
    assert checks["can.interface"].blocking
    assert checks["can.interface"].commands == ("sudo deploy/can-up.sh my_rig.toml",)
    root = _fake_if(tmp_path / "a", "can0", up=False, qlen=24)
    checks = _can(rig, root, good)
    assert checks["can.up"].blocking and checks["can.bitrate"].status == OK
    root = _fake_if(tmp_path / "b", "can0", up=True, qlen=24)
    checks = _can(rig, root, good)
    assert all(c.status == OK for c in checks.values()), checks
    checks = _can(rig, root, {"bitrate": 500_000})
    assert checks["can.bitrate"].blocking and "500000" in checks["can.bitrate"].detail
    checks = _can(rig, root, {"bitrate": 1_000_000, "state": "BUS-OFF"})
    assert checks["can.bitrate"].blocking and "BUS-OFF" in checks["can.bitrate"].detail


def test_can_txqueuelen_against_one_cycle(rig, tmp_path):
    need = frames_per_cycle(rig)
    assert need == 6  # SYNC, 4 RPDOs, the master heartbeat
    good = {"bitrate": 1_000_000}
    for qlen, status in ((need - 1, MISSING), (10, DEGRADED), (can_setup(rig).txqueuelen, OK),
                         (1000, OK)):
        root = _fake_if(tmp_path / str(qlen), "can0", up=True, qlen=qlen)
        c = _can(rig, root, good)["can.txqueuelen"]
        assert c.status == status, (qlen, c)


def test_vcan_has_no_bitrate(rig, tmp_path):
    r = dataclasses.replace(rig, bus=BusConfig(channel="vcan0"))
    root = _fake_if(tmp_path, "vcan0", up=True, qlen=1000)
    checks = _can(r, root, {})
    assert checks["can.bitrate"].status == OK and "vcan" in checks["can.bitrate"].detail
    assert can_setup(r).kind == "vcan"


def test_no_af_can_is_missing_with_the_module_fix(rig):
    checks = can_checks(rig, RIG_PATH, probe_kernel=False, af_can_problem="CONFIG_CAN is off")
    assert [c.name for c in checks] == ["can.kernel"] and checks[0].blocking
    assert "CONFIG_CAN is off" in checks[0].detail


def test_parse_ip_details():
    text = json.dumps([{"ifname": "can0", "flags": ["NOARP", "UP", "LOWER_UP"], "txqlen": 24,
                        "linkinfo": {"info_kind": "can", "info_data": {
                            "state": "ERROR-ACTIVE", "restart_ms": 0,
                            "bittiming": {"bitrate": 1000000, "sample_point": "0.875"}}}}])
    d = parse_ip_details(text)
    assert d["bitrate"] == 1_000_000 and d["state"] == "ERROR-ACTIVE" and d["txqlen"] == 24
    assert parse_ip_details(json.dumps([{"ifname": "lo", "txqlen": 1000}]))["bitrate"] is None
    with pytest.raises(ValueError, match="not understood"):
        parse_ip_details("Device does not exist")


# ------------------------------------------------------------------------------ tracker


def test_tracker_port_kinds(rig, tmp_path, monkeypatch):
    plain = tmp_path / "plain"
    plain.write_text("")
    r = dataclasses.replace(rig, tracker=TrackerConfig(port=str(plain)))
    (c,) = tracker_checks(r, RIG_PATH, probe=False)
    assert c.blocking and "not a character device" in c.detail
    master, slave = os.openpty()
    try:
        pty = os.ttyname(slave)
        (c,) = tracker_checks(r, RIG_PATH, port=pty, probe=False)
        assert c.status == OK
        # a port this user may not open (root may open anything, so the check is isolated)
        monkeypatch.setattr(doctor_checks.os, "access", lambda *_: False)
        (c,) = tracker_checks(r, RIG_PATH, port=pty, probe=False)
        assert c.blocking and "not readable and writable" in c.detail
        assert COMMANDS["groups"] in c.commands and "join group" in c.fix
    finally:
        os.close(master)
        os.close(slave)


def test_tracker_that_does_not_answer_is_missing(rig):
    master, slave = os.openpty()  # a port nobody answers on
    try:
        checks = tracker_checks(rig, RIG_PATH, port=os.ttyname(slave))
    finally:
        os.close(master)
        os.close(slave)
    assert _by_name(checks)["tracker.answers"].blocking


def test_missing_tool_rom_is_named(rig, tmp_path):
    r = dataclasses.replace(rig, tracker=TrackerConfig(tool_rom=str(tmp_path / "x.rom")))
    assert _by_name(tracker_checks(r, RIG_PATH, probe=False))["tracker.rom"].blocking


# ------------------------------------------------------------------------ CPUs, kernel


def _fake_cpus(root: Path, governors: list[str] | None, isolated: str) -> Path:
    cpu = root / "devices" / "system" / "cpu"
    cpu.mkdir(parents=True)
    (cpu / "isolated").write_text(isolated + "\n")
    for i, g in enumerate(governors or []):
        d = cpu / f"cpu{i}" / "cpufreq"
        d.mkdir(parents=True)
        (d / "scaling_governor").write_text(g + "\n")
    return root


def test_cpu_governor_and_isolated_cores(rig, tmp_path):
    n = os.cpu_count() or 1
    last = n - 1
    root = _fake_cpus(tmp_path / "a", ["performance", "powersave"], "")
    checks = _by_name(cpu_checks(rig, RIG_PATH, sys_root=root))
    assert checks["cpu.governor"].status == DEGRADED
    assert checks["cpu.governor"].commands == (COMMANDS["governor"],)
    assert checks["cpu.isolated"].status == DEGRADED and f"isolcpus={last}" in \
        checks["cpu.isolated"].fix
    root = _fake_cpus(tmp_path / "b", None, str(last))
    checks = _by_name(cpu_checks(rig, RIG_PATH, sys_root=root))
    assert checks["cpu.governor"].status == OK and "no cpufreq" in checks["cpu.governor"].detail
    assert checks["cpu.isolated"].status == DEGRADED and f"cpu = {last}" in \
        checks["cpu.isolated"].fix  # isolated, but the loop is not pinned
    pinned = dataclasses.replace(rig, loop=dataclasses.replace(rig.loop, cpu=last))
    assert _by_name(cpu_checks(pinned, RIG_PATH, sys_root=root))["cpu.isolated"].status == OK
    too_far = dataclasses.replace(rig, loop=dataclasses.replace(rig.loop, cpu=n + 3))
    assert _by_name(cpu_checks(too_far, RIG_PATH, sys_root=root))["cpu.isolated"].blocking


def test_parse_cpu_list():
    assert parse_cpu_list("0-2,5\n") == [0, 1, 2, 5]
    assert parse_cpu_list("\n") == []
    with pytest.raises(ValueError, match="not understood"):
        parse_cpu_list("a-b")


def test_cpu_latency_check_says_whether_the_pm_qos_request_can_be_held(tmp_path, monkeypatch):
    from tdcr import doctor_checks
    from tdcr.doctor_checks import cpu_latency_check

    c = cpu_latency_check(RIG_PATH, device=str(tmp_path / "absent"))
    assert c.status == DEGRADED and "absent" in c.detail and not c.commands
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    assert cpu_latency_check(RIG_PATH, device=str(dev)).status == OK
    # as a user outside group tdcr (root may write whatever the mode: the answer is faked)
    monkeypatch.setattr(doctor_checks.os, "access", lambda path, mode: False)
    c = cpu_latency_check(RIG_PATH, device=str(dev))
    assert c.status == DEGRADED and "not writable" in c.detail
    assert c.commands == (COMMANDS["udev_realtime"], COMMANDS["udev_reload_latency"])


def test_preempt_rt_detection(tmp_path):
    (c,) = kernel_checks(RIG_PATH, sys_root=tmp_path, uname_version="#1 SMP PREEMPT_RT Debian")
    assert c.status == OK
    (c,) = kernel_checks(RIG_PATH, sys_root=tmp_path, uname_version="#1 SMP PREEMPT_DYNAMIC")
    assert c.status == DEGRADED and c.commands == (COMMANDS["rt_kernel"],)
    (tmp_path / "kernel").mkdir()
    (tmp_path / "kernel" / "realtime").write_text("1\n")
    (c,) = kernel_checks(RIG_PATH, sys_root=tmp_path, uname_version="#1 SMP")
    assert c.status == OK

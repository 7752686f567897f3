"""The checks of ``tdcr doctor``: is this machine ready to run the rig?

Each check returns :class:`Check` records: a status (``ok`` / ``degraded`` / ``missing``), what
was found, and the fix. ``required`` checks (CAN bus, drives, tracker) stop a run when missing;
the others only make it run worse (no real-time priority, frequency scaling, ...).

The commands in the fixes are the templates of :data:`COMMANDS` (``{rig}`` is the rig file), the
same ones ``docs/deploy.md`` documents; ``deploy/`` holds the files they install.
"""

from __future__ import annotations

import grp
import json
import os
import platform
import re
import shlex
import socket
import stat
import subprocess
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from controller.rig_config import RigConfig

__all__ = [
    "COMMANDS",
    "DEGRADED",
    "MISSING",
    "OK",
    "CanSetup",
    "Check",
    "can_checks",
    "can_setup",
    "cpu_checks",
    "cpu_latency_check",
    "drive_checks",
    "frames_per_cycle",
    "kernel_checks",
    "parse_cpu_list",
    "parse_ip_details",
    "realtime_checks",
    "reference_checks",
    "rom_check",
    "torch_check",
    "tracker_checks",
]

OK, DEGRADED, MISSING = "ok", "degraded", "missing"
_ROOT = Path(__file__).resolve().parents[1]

#: Fix commands (run from the project folder); ``{rig}`` is the rig file. docs/deploy.md
#: shows each of them with ``"$RIG"`` in place of ``{rig}``.
COMMANDS: dict[str, str] = {
    "can_modules": "sudo modprobe -a can can_raw can_dev",
    "can_up": "sudo deploy/can-up.sh {rig}",
    "udev": "sudo install -m 644 deploy/99-tdcr-tracker.rules /etc/udev/rules.d/",
    "udev_reload": "sudo udevadm control --reload-rules && sudo udevadm trigger",
    "groups": 'sudo groupadd -f tdcr && sudo usermod -aG tdcr,dialout "$USER"',
    "limits": "sudo install -m 644 deploy/tdcr-limits.conf /etc/security/limits.d/",
    "udev_realtime": "sudo install -m 644 deploy/99-tdcr-realtime.rules /etc/udev/rules.d/",
    "udev_reload_latency": "sudo udevadm control --reload-rules && "
                           "sudo udevadm trigger --name-match=cpu_dma_latency",
    "rt_kernel": "sudo apt install linux-image-rt-amd64",
    "governor": "echo performance | sudo tee /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor",
    "grub": "sudo update-grub",
    "sim": "tdcr sim --lockstep --pty-link /tmp/tdcr-tracker",
    "sim_tcp": "tdcr sim --lockstep --tracker-tcp 8765",
}

# A transmit queue of this many cycles lets a burst through (a late tick's frames, bring-up SDOs)
# without letting stale setpoints pile up behind a blocked bus.
TXQUEUE_CYCLES = 4
IFF_UP = 0x1


@dataclass(frozen=True)
class Check:
    """One finding: ``status`` ok / degraded / missing, ``detail`` what was seen, ``fix``."""

    name: str
    status: str
    detail: str
    fix: str = ""
    required: bool = False
    commands: tuple[str, ...] = ()

    @property
    def blocking(self) -> bool:
        """True when a run cannot go on: a required check is missing."""
        return self.required and self.status == MISSING

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        d = asdict(self)
        d["commands"] = list(self.commands)
        return d


def _cmd(key: str, rig_path: str) -> str:
    return COMMANDS[key].format(rig=shlex.quote(rig_path))


def _fix(text: str, keys: Iterable[str], rig_path: str) -> tuple[str, tuple[str, ...]]:
    cmds = tuple(_cmd(k, rig_path) for k in keys)
    return (text + (": " + " ; ".join(cmds) if cmds else "")), cmds


def _check(name: str, status: str, detail: str, text: str = "", keys: Iterable[str] = (),
           rig_path: str = "", required: bool = False) -> Check:
    fix, cmds = _fix(text, keys, rig_path) if text or keys else ("", ())
    return Check(name, status, detail, fix, required, cmds)


# ------------------------------------------------------------------------------------ CAN


def frames_per_cycle(rig: RigConfig) -> int:
    """CAN frames the loop queues per cycle: one RPDO per drive, SYNC, the master heartbeat."""
    return len(rig.drives.node_ids) + 2


@dataclass(frozen=True)
class CanSetup:
    """What ``deploy/can-up.sh`` applies: interface, kind (can | vcan), bit/s, queue length."""

    channel: str
    kind: str
    bitrate: int
    txqueuelen: int

    def shell(self) -> str:
        """``KEY=value`` words for the script's ``eval``-free parsing."""
        return (f"CHANNEL={self.channel} KIND={self.kind} BITRATE={self.bitrate} "
                f"TXQUEUELEN={self.txqueuelen}")


def can_setup(rig: RigConfig) -> CanSetup:
    """The CAN interface set-up of a rig; ValueError when its bus is not SocketCAN."""
    bus = rig.bus
    if bus.interface != "socketcan":
        raise ValueError(f"bus.interface = {bus.interface!r}: only a socketcan bus is set up "
                         "with ip link (remote and virtual buses need no set-up)")
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,15}", bus.channel):
        raise ValueError(f"bus.channel = {bus.channel!r} is not a network interface name")
    kind = "vcan" if bus.channel.startswith("vcan") else "can"
    return CanSetup(bus.channel, kind, int(bus.bitrate), TXQUEUE_CYCLES * frames_per_cycle(rig))


def parse_ip_details(text: str) -> dict[str, Any]:
    """From ``ip -details -json link show IF``: kind, state, bitrate (None if not shown), txqlen."""
    try:
        links = json.loads(text)
        link = links[0]
    except (ValueError, IndexError, KeyError, TypeError) as exc:
        raise ValueError(f"ip -details -json output not understood: {exc}") from None
    info = link.get("linkinfo", {})
    data = info.get("info_data", {}) or {}
    timing = data.get("bittiming", {}) or {}
    return {"kind": info.get("info_kind"), "state": data.get("state"),
            "bitrate": timing.get("bitrate"), "txqlen": link.get("txqlen"),
            "flags": link.get("flags", [])}


def _ip_details(channel: str) -> dict[str, Any] | None:
    try:
        out = subprocess.run(["ip", "-details", "-json", "link", "show", channel],
                             capture_output=True, text=True, timeout=5, check=True).stdout
        return parse_ip_details(out)
    except (OSError, subprocess.SubprocessError, ValueError):
        return None


def _af_can_problem() -> str | None:
    from firmware_bridge.transport import _socketcan_kernel_support

    return _socketcan_kernel_support()


def _remote_check(rig: RigConfig, rig_path: str) -> Check:
    from firmware_bridge.transport import TransportError, _remote_ws_url

    try:
        url = _remote_ws_url(rig.bus.channel, allow_nonlocal=False)
    except TransportError as exc:
        return _check("can.bus", MISSING, str(exc), "set [bus] channel to the URL of tdcr sim's "
                      "READY line", required=True)
    host_port = url.removeprefix("ws://").rstrip("/")
    host, port = host_port.rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=1.0):
            pass
    except OSError as exc:
        return _check("can.bus", MISSING, f"remote bus {url}: nothing answers ({exc.strerror})",
                      "start the emulated rig and put its bus URL in the rig file", ["sim"],
                      rig_path, required=True)
    return _check("can.bus", OK, f"remote: a python-can-remote bus at {url} (the emulated rig, "
                  "tdcr sim, or a bus server), not hardware; no CAN interface to set up",
                  required=True)


def can_checks(rig: RigConfig, rig_path: str, *, sysfs: Path = Path("/sys/class/net"),
               details: dict[str, Any] | None = None, af_can_problem: str | None = None,
               probe_kernel: bool = True) -> list[Check]:
    """The CAN interface of the rig's ``[bus]``: kernel support, exists, up, bitrate, queue.

    ``sysfs`` / ``details`` (parsed ``ip -details``) / ``af_can_problem`` replace what is read
    from the machine (tests); ``probe_kernel`` False takes ``af_can_problem`` as given.
    """
    bus = rig.bus
    if bus.interface == "remote":
        return [_remote_check(rig, rig_path)]
    if bus.interface == "virtual":
        return [_check("can.bus", MISSING, f"virtual: python-can's in-process bus "
                       f"{bus.channel!r}, for unit tests only; no drive outside this process "
                       "can answer on it", "set [bus] interface = \"socketcan\" and channel = "
                       "\"can0\" for the lab PC", required=True)]
    problem = _af_can_problem() if probe_kernel else af_can_problem
    if problem is not None:
        return [_check("can.kernel", MISSING, f"no SocketCAN: {problem}",
                       "boot a kernel with CONFIG_CAN, CONFIG_CAN_RAW and your adapter's driver "
                       "(gs_usb, peak_usb, ...), or load the modules", ["can_modules"], rig_path,
                       required=True)]
    checks = [_check("can.kernel", OK, "SocketCAN available (AF_CAN sockets open)",
                     required=True)]
    ch = bus.channel
    base = sysfs / ch
    setup = can_setup(rig)
    if not base.exists():
        what = ("create it" if setup.kind == "vcan" else
                "plug in the USB-CAN adapter (ip link must list it), then bring it up")
        checks.append(_check("can.interface", MISSING, f"no network interface {ch!r}",
                             what, ["can_up"], rig_path, required=True))
        return checks
    checks.append(_check("can.interface", OK, f"{ch} exists", required=True))
    try:
        flags = int((base / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        flags = 0
    if not flags & IFF_UP:
        checks.append(_check("can.up", MISSING, f"{ch} is down", "bring it up with the rig's "
                             "bitrate and queue length", ["can_up"], rig_path, required=True))
    else:
        checks.append(_check("can.up", OK, f"{ch} is up", required=True))
    if details is None:
        details = _ip_details(ch) or {}
    if setup.kind == "vcan":
        checks.append(_check("can.bitrate", OK, f"{ch} is a vcan (no bit rate; frames never "
                             "leave the machine)", required=True))
    elif details.get("bitrate") is None:
        checks.append(_check("can.bitrate", DEGRADED, f"{ch}: bit rate not reported by ip "
                             "-details (not configured yet?)", "set it", ["can_up"], rig_path,
                             required=True))
    elif int(details["bitrate"]) != bus.bitrate:
        checks.append(_check("can.bitrate", MISSING, f"{ch} runs at {details['bitrate']} bit/s, "
                             f"the rig file says {bus.bitrate}: the drives will not answer",
                             "set the rig's bit rate", ["can_up"], rig_path, required=True))
    else:
        state = details.get("state")
        checks.append(_check("can.bitrate", OK, f"{bus.bitrate} bit/s" +
                             (f", controller state {state}" if state else ""), required=True))
        if state == "BUS-OFF":
            checks[-1] = _check("can.bitrate", MISSING, f"{ch} is BUS-OFF (wiring, termination "
                                "or a node at another bit rate)", "check the 120 ohm "
                                "terminations and node bit rates, then restart the interface",
                                ["can_up"], rig_path, required=True)
    try:
        qlen = int((base / "tx_queue_len").read_text().strip())
    except (OSError, ValueError):
        qlen = -1
    need = frames_per_cycle(rig)
    if qlen < need:
        checks.append(_check("can.txqueuelen", MISSING, f"{ch} txqueuelen {qlen} < {need} frames "
                             "of one cycle: sends fail with ENOBUFS every cycle",
                             f"set txqueuelen {setup.txqueuelen}", ["can_up"], rig_path,
                             required=True))
    elif qlen < setup.txqueuelen:
        checks.append(_check("can.txqueuelen", DEGRADED, f"{ch} txqueuelen {qlen}: one cycle "
                             f"({need} frames) fits, a late cycle's burst may not",
                             f"set txqueuelen {setup.txqueuelen}", ["can_up"], rig_path))
    else:
        checks.append(_check("can.txqueuelen", OK, f"{ch} txqueuelen {qlen} >= "
                             f"{setup.txqueuelen} ({TXQUEUE_CYCLES} cycles of {need} frames)"))
    return checks


# --------------------------------------------------------------------------------- drives


def drive_checks(rig: RigConfig, rig_path: str, bus_usable: bool = True,
                 sdo_timeout_s: float = 0.5) -> list[Check]:
    """Each drive answers an SDO read of 0x1000 (device type) and 0x1018:1 (vendor id).

    Nothing moves: no NMT command is sent; SDOs are answered in pre-operational and operational.
    """
    if not bus_usable:
        return [_check("drives", MISSING, "not tried: the CAN bus is not usable (see can.*)",
                       required=True)]
    import can
    import canopen
    from canopen.sdo import SdoAbortedError, SdoCommunicationError

    from firmware_bridge import epos4_od as eod
    from firmware_bridge.transport import open_bus_from_rig

    try:
        bus = open_bus_from_rig(rig.bus)
    except Exception as exc:  # python-can raises many kinds; the message names the cause
        return [_check("drives", MISSING, f"cannot open the bus: {exc}", required=True)]
    checks = []
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, 0.02)
    try:
        for tendon, node_id in enumerate(rig.drives.node_ids, start=1):
            node = canopen.RemoteNode(node_id, str(eod.EDS_PATH))
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            node.sdo.MAX_RETRIES = 1  # one request (canopen counts the first try)
            network.add_node(node)
            name = f"drive.{tendon}"
            try:
                dtype = int.from_bytes(node.sdo.upload(eod.DEVICE_TYPE, 0), "little")
                vendor = int.from_bytes(node.sdo.upload(eod.IDENTITY, 1), "little")
            except (SdoAbortedError, SdoCommunicationError) as exc:
                checks.append(_check(name, MISSING, f"node {node_id} (tendon {tendon}): SDO read "
                                     f"of 0x1000 failed: {exc or 'no response'}",
                                     "power the drive; check its node id (DIP switches) against "
                                     "[drives] node_ids, the bit rate and both 120 ohm "
                                     "terminations", required=True))
                continue
            maxon = vendor == eod.MAXON_VENDOR_ID
            checks.append(_check(name, OK if maxon else DEGRADED,
                                 f"node {node_id} (tendon {tendon}): device type 0x{dtype:08X}, "
                                 f"vendor 0x{vendor:X}" + ("" if maxon else " (not maxon)"),
                                 "" if maxon else "this is not an EPOS4: check node_ids",
                                 required=True))
    finally:
        network.notifier.stop(1.0)
        bus.shutdown()
    return checks


# -------------------------------------------------------------------------------- tracker


def tracker_checks(rig: RigConfig, rig_path: str, port: str | None = None,
                   probe: bool = True) -> list[Check]:
    """The tracker's port and, when ``probe``, that a tracker answers INIT on it; the tool ROM.

    A serial port (``/dev/...``) must exist and be a character device this user may read and
    write; a TCP address (``tcp://HOST[:PORT]``, a Vega on Ethernet) must take a connection
    (not tried without ``probe``). The tool ROM file must exist and hold 1..1024 bytes; once a
    tracker has answered, a real one (not the emulated tracker, told by its VER reply) must not
    get the shipped placeholder ROM (an empty ``tool_rom``)."""
    from firmware_bridge.ndi.tcp import is_tcp_port

    port = port or rig.tracker.port
    checks: list[Check] = []
    rom = rig.tracker.tool_rom
    rom_bad = _rom_file_problem(rom)
    if rom_bad is not None:
        checks.append(rom_bad)
    port_check = (_tcp_port_check(port, rig_path, probe) if is_tcp_port(port)
                  else _serial_port_check(port, rig_path))
    checks.append(port_check)
    if port_check.status != OK or not probe:
        return checks
    answers, ver = _tracker_answers(port)
    checks.append(answers)
    if ver and rom_bad is None:
        checks.append(rom_check(rom, ver))
    return checks


def _rom_file_problem(rom: str) -> Check | None:
    from firmware_bridge.ndi.protocol import ROM_MAX_BYTES

    if not rom:
        return None
    if not Path(rom).is_file():
        return _check("tracker.rom", MISSING, f"tool ROM {rom!r} does not exist",
                      "set [tracker] tool_rom to the marker's .rom file", required=True)
    size = Path(rom).stat().st_size
    if not 0 < size <= ROM_MAX_BYTES:
        return _check("tracker.rom", MISSING, f"tool ROM {rom!r} holds {size} bytes, not "
                      f"1..{ROM_MAX_BYTES}: not a tool definition file", ROM_SOURCE,
                      required=True)
    return None


#: where a tool's ROM file comes from (the fix of a placeholder or broken tool ROM)
ROM_SOURCE = ("get the tool's own ROM file (.rom, its tool definition): from the tool's "
              "manufacturer (NDI's passive tools: from NDI, named by the tool's part number; "
              "another vendor's marker: from that vendor), or for a marker of your own, "
              "characterised with NDI 6D Architect (NDI Toolbox can track it to check it); then "
              "set [tracker] tool_rom = \"/path/to/tool.rom\" in the rig file")


def rom_check(rom: str, ver: str) -> Check:
    """The tool ROM against the tracker whose VER reply is ``ver``: the placeholder (an empty
    ``tool_rom`` or the shipped file) only for the emulated tracker."""
    from firmware_bridge.ndi import default_rom_path, is_placeholder_rom
    from firmware_bridge.ndi.protocol import is_emulated_tracker

    path = rom or default_rom_path()
    placeholder = is_placeholder_rom(Path(path).read_bytes())
    what = (f"tool ROM {rom!r}" if rom else "no [tracker] tool_rom") + (
        " (the shipped placeholder)" if placeholder else "")
    if is_emulated_tracker(ver):
        return _check("tracker.rom", OK, f"{what}: the emulated tracker takes any ROM",
                      required=True)
    if placeholder:
        return _check("tracker.rom", MISSING, f"{what}, but the tracker is a real NDI one "
                      f"({_ver_name(ver)}): the placeholder is no NDI tool definition and it "
                      "would not track the tip marker", ROM_SOURCE, required=True)
    return _check("tracker.rom", OK, f"{what} for {_ver_name(ver)}", required=True)


def _ver_name(ver: str) -> str:
    for line in ver.splitlines():
        if line.startswith("Freeze Tag:"):
            return line.split(":", 1)[1].strip()
    return ver.splitlines()[0].strip() if ver.strip() else "unnamed tracker"


def _serial_port_check(port: str, rig_path: str) -> Check:
    if not os.path.exists(port):
        return _check("tracker.port", MISSING, f"{port} does not exist", "plug in the "
                      "tracker; for a stable name install the udev rule and set "
                      "[tracker] port = \"/dev/tdcr-tracker\" (a Vega on Ethernet: "
                      "port = \"tcp://ADDRESS:8765\")", ["udev", "udev_reload"],
                      rig_path, required=True)
    st = os.stat(port)
    real = os.path.realpath(port)
    where = port if real == port else f"{port} -> {real}"
    if not stat.S_ISCHR(st.st_mode):
        return _check("tracker.port", MISSING, f"{where} is not a character device",
                      "set [tracker] port to the tracker's serial device", required=True)
    if not os.access(port, os.R_OK | os.W_OK):
        try:
            group = grp.getgrgid(st.st_gid).gr_name
        except KeyError:
            group = str(st.st_gid)
        return _check("tracker.port", MISSING, f"{where} (group {group}, mode "
                      f"{stat.filemode(st.st_mode)}) is not readable and writable by "
                      "this user", f"join group {group} (dialout with the udev rule) and "
                      "log in again", ["groups", "udev", "udev_reload"], rig_path,
                      required=True)
    return _check("tracker.port", OK, f"{where} readable and writable", required=True)


def _tcp_port_check(port: str, rig_path: str, probe: bool) -> Check:
    """A Vega over Ethernet: the address is well formed and, when ``probe``, takes a TCP
    connection (closed again at once)."""
    from firmware_bridge.ndi.tcp import TcpLine, format_tcp_port, parse_tcp_port

    try:
        host, number = parse_tcp_port(port)
    except ValueError as exc:
        return _check("tracker.port", MISSING, f"{port}: {exc}", "set [tracker] port = "
                      "\"tcp://ADDRESS:8765\" (the Vega's host name or IP address)",
                      required=True)
    url = format_tcp_port(host, number)
    if not probe:
        return _check("tracker.port", OK, f"{url}: a Vega over Ethernet (not contacted: "
                      "--offline)", required=True)
    try:
        TcpLine(url, connect_timeout_s=TCP_CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        if host in ("127.0.0.1", "localhost", "::1"):
            return _check("tracker.port", MISSING, str(exc), "start the emulated rig with "
                          f"the tracker on port {number} (tdcr sim --tracker-tcp PORT; this "
                          "serves the Vega's 8765)", ["sim_tcp"], rig_path, required=True)
        return _check("tracker.port", MISSING, str(exc), "power the Vega, connect it to this "
                      "PC's network (its Ethernet port, a switch or a direct cable), and check "
                      "its address in [tracker] port (the host name or IP address the Vega "
                      "shows or was given by DHCP; TCP port 8765, which a firewall must let "
                      "through)", required=True)
    return _check("tracker.port", OK, f"{url} takes TCP connections", required=True)


#: how long the doctor waits for a TCP connection to the tracker (s)
TCP_CONNECT_TIMEOUT_S = 2.0


def _tracker_answers(port: str) -> tuple[Check, str]:
    """The ``tracker.answers`` check and the tracker's VER reply (empty when it did not)."""
    from firmware_bridge.ndi.client import NdiClient
    from firmware_bridge.ndi.protocol import NdiProtocolError
    from firmware_bridge.ndi.tcp import is_tcp_port

    try:
        with NdiClient(port, timeout_s=1.0, reset_timeout_s=3.0,
                       connect_timeout_s=TCP_CONNECT_TIMEOUT_S) as client:
            # INIT (on a serial line a break first if needed; the baud stays put)
            client.connect(9600)
            ver = client.version()
    except (OSError, NdiProtocolError) as exc:
        cable = "the Ethernet cable and address" if is_tcp_port(port) else "the cable"
        return _check("tracker.answers", MISSING, f"{port}: no NDI tracker answers INIT ({exc})",
                      f"power the tracker (its system control unit), check {cable}; close any "
                      "other program using the tracker (fuser -v the port; a Vega: another "
                      "host's connection)", required=True), ""
    first = ver.splitlines()[0].strip() if ver.strip() else ""
    return _check("tracker.answers", OK, f"{port}: INIT OKAY; {first}", required=True), ver


# ------------------------------------------------------------------------------- realtime

_PROBE = """
import json, resource, sys
from controller.loop.realtime import realtime_setup
r = realtime_setup(priority=int(sys.argv[1]), warn=False)
rt = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
ml = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
inf = resource.RLIM_INFINITY
print(json.dumps({"report": r.as_dict(), "rtprio": -1 if rt == inf else rt,
                  "memlock": -1 if ml == inf else ml}))
"""


def _limit_text(value: int, unit: str = "") -> str:
    return "unlimited" if value < 0 else f"{value}{unit}"


def realtime_checks(rig: RigConfig, rig_path: str) -> list[Check]:
    """SCHED_FIFO at ``loop.rt_priority`` and mlockall, tried in a child process (the doctor
    itself stays as it is), with the RLIMIT_RTPRIO / RLIMIT_MEMLOCK limits."""
    env = dict(os.environ, PYTHONPATH=str(_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    try:
        out = subprocess.run([sys.executable, "-c", _PROBE, str(rig.loop.rt_priority)],
                             capture_output=True, text=True, timeout=30, env=env, cwd=str(_ROOT),
                             check=True).stdout
        res = json.loads(out.strip().splitlines()[-1])
    except (OSError, subprocess.SubprocessError, ValueError, IndexError) as exc:
        return [_check("rt.sched_fifo", DEGRADED, f"probe failed: {exc}")]
    rep = res["report"]
    rtprio, memlock = res["rtprio"], res["memlock"]
    prio = rig.loop.rt_priority
    fix = ("install the limits for group tdcr and log in again (or run the systemd unit, which "
           "has CAP_SYS_NICE and CAP_IPC_LOCK)")
    checks = []
    if rep["sched_fifo"]:
        how = (f"RLIMIT_RTPRIO {_limit_text(rtprio)}" if rtprio < 0 or rtprio >= prio else
               f"by CAP_SYS_NICE or root; RLIMIT_RTPRIO is {rtprio}")
        checks.append(_check("rt.sched_fifo", OK, f"SCHED_FIFO {prio} permitted ({how})"))
    else:
        checks.append(_check("rt.sched_fifo", DEGRADED, f"SCHED_FIFO {prio} refused (RLIMIT_RTPRIO "
                             f"{_limit_text(rtprio)}): the loop runs at normal priority", fix,
                             ["groups", "limits"], rig_path))
    ml = _limit_text(memlock if memlock < 0 else memlock // 1024, " KiB")
    if rep["memory_locked"]:
        checks.append(_check("rt.memlock", OK, f"mlockall permitted (RLIMIT_MEMLOCK {ml})"))
    else:
        checks.append(_check("rt.memlock", DEGRADED, f"mlockall refused (RLIMIT_MEMLOCK {ml}): "
                             "pages may be swapped out during the cycle", fix,
                             ["groups", "limits"], rig_path))
    return checks


# ------------------------------------------------------------------------ kernel and CPUs


def kernel_checks(rig_path: str, sys_root: Path = Path("/sys"),
                  uname_version: str | None = None) -> list[Check]:
    """PREEMPT_RT or not (``/sys/kernel/realtime``, ``uname -v``)."""
    version = platform.uname().version if uname_version is None else uname_version
    flag = sys_root / "kernel" / "realtime"
    rt = (flag.exists() and flag.read_text().strip() == "1") or "PREEMPT_RT" in version
    if rt:
        return [_check("kernel.preempt_rt", OK, f"PREEMPT_RT kernel ({version})")]
    return [_check("kernel.preempt_rt", DEGRADED, f"not PREEMPT_RT ({version}): wake-up "
                   "latencies of up to milliseconds", "install a real-time kernel and boot it",
                   ["rt_kernel"], rig_path)]


def cpu_latency_check(rig_path: str, device: str | None = None) -> Check:
    """Whether this user may hold the CPUs' wake-up latency down (PM QoS device writable; the
    controller asks for 0 us while it runs in real time: controller.loop.realtime)."""
    from controller.loop.realtime import CPU_LATENCY_DEVICE

    dev = CPU_LATENCY_DEVICE if device is None else device
    if not os.path.exists(dev):
        return _check("rt.cpu_latency", DEGRADED, f"{dev} absent: this kernel has no PM QoS "
                      "request; idle CPUs may wake the loop late")
    if os.access(dev, os.W_OK):
        return _check("rt.cpu_latency", OK, f"{dev} writable: idle CPUs are kept awake while "
                      "the loop runs")
    return _check("rt.cpu_latency", DEGRADED, f"{dev} not writable by this user: idle CPUs may "
                  "wake the loop late (up to ms on a VM)", "install the udev rule for group tdcr",
                  ["udev_realtime", "udev_reload_latency"], rig_path)


def parse_cpu_list(text: str) -> list[int]:
    """CPUs of a sysfs cpu list such as ``2-3,6``."""
    cpus: list[int] = []
    for part in text.strip().split(","):
        if not part:
            continue
        lo, _, hi = part.partition("-")
        try:
            cpus.extend(range(int(lo), int(hi or lo) + 1))
        except ValueError:
            raise ValueError(f"cpu list {text!r} not understood") from None
    return cpus


def cpu_checks(rig: RigConfig, rig_path: str, sys_root: Path = Path("/sys")) -> list[Check]:
    """CPU frequency governors and isolated cores against ``loop.cpu``."""
    cpu_dir = sys_root / "devices" / "system" / "cpu"
    checks = []
    govs = sorted(cpu_dir.glob("cpu[0-9]*/cpufreq/scaling_governor"))
    if not govs:
        checks.append(_check("cpu.governor", OK, "no cpufreq interface: the frequency is not "
                             "scaled by this kernel (a VM, or the firmware owns it)"))
    else:
        found = {g.parent.parent.name: g.read_text().strip() for g in govs}
        slow = {c: g for c, g in found.items() if g != "performance"}
        if slow:
            names = ", ".join(sorted(set(slow.values())))
            checks.append(_check("cpu.governor", DEGRADED, f"governor {names} on "
                                 f"{len(slow)} of {len(found)} CPUs: the clock ramps under load",
                                 "use the performance governor", ["governor"], rig_path))
        else:
            checks.append(_check("cpu.governor", OK, f"performance on all {len(found)} CPUs"))
    iso_file = cpu_dir / "isolated"
    isolated = parse_cpu_list(iso_file.read_text()) if iso_file.exists() else []
    n = os.cpu_count() or 1
    want = rig.loop.cpu
    grub = (f'add "isolcpus={n - 1} nohz_full={n - 1} rcu_nocbs={n - 1}" to GRUB_CMDLINE_LINUX '
            f"in /etc/default/grub and set [loop] cpu = {n - 1} in the rig file; then update "
            "the boot loader and reboot")
    if want >= n:
        checks.append(_check("cpu.isolated", MISSING, f"[loop] cpu = {want}, but this machine has "
                             f"CPUs 0..{n - 1}", "set [loop] cpu to one of them (or -1)",
                             required=True))
    elif not isolated:
        checks.append(_check("cpu.isolated", DEGRADED, "no isolated CPU: the loop shares its CPU "
                             "with everything else", grub, ["grub"], rig_path))
    elif want < 0:
        checks.append(_check("cpu.isolated", DEGRADED, f"CPUs {isolated} isolated, but [loop] "
                             "cpu = -1 (not pinned)", f"set [loop] cpu = {isolated[-1]}"))
    elif want not in isolated:
        checks.append(_check("cpu.isolated", DEGRADED, f"[loop] cpu = {want} is not among the "
                             f"isolated CPUs {isolated}", f"set [loop] cpu = {isolated[-1]}"))
    else:
        checks.append(_check("cpu.isolated", OK, f"loop pinned to isolated CPU {want}"))
    return checks


def torch_check() -> Check:
    """torch's thread settings (the loop and the learner each run torch on one thread)."""
    import torch

    n = os.cpu_count() or 1
    omp = os.environ.get("OMP_NUM_THREADS")
    detail = (f"torch {torch.__version__}: {torch.get_num_threads()} intra-op threads by default"
              f"{f' (OMP_NUM_THREADS={omp})' if omp else ''}, {n} CPUs; the loop and the learner "
              "set 1 thread each")
    if n < 2:
        return Check("torch.threads", DEGRADED, detail + ": the loop and the learner share one "
                     "CPU", "use a machine with 2 or more cores")
    return Check("torch.threads", OK, detail)



def reference_checks(rig: RigConfig) -> list[Check]:
    """The reference tool's ROM (``[tracker] reference_rom``), when one is set: the file
    exists and holds 1..1024 bytes (``"placeholder"``: the shipped placeholder, which only the
    emulated tracker reports). None set: nothing to check (the tip is measured in the tracker
    frame, and a moved camera stops a run: docs/controller.md)."""
    from firmware_bridge.ndi.protocol import ROM_MAX_BYTES
    from firmware_bridge.ndi.tools import reference_rom_source

    path = reference_rom_source(rig.tracker.reference_rom)
    if path is None:
        return []
    fix = ("set [tracker] reference_rom to the reference tool's .rom file (its tool "
           "definition), or \"\" for none")
    if not Path(path).is_file():
        return [_check("tracker.reference_rom", MISSING, f"reference ROM {path!r} does not "
                       "exist", fix, required=True)]
    size = Path(path).stat().st_size
    if not 0 < size <= ROM_MAX_BYTES:
        return [_check("tracker.reference_rom", MISSING, f"reference ROM {path!r} holds {size} "
                       f"bytes, not 1..{ROM_MAX_BYTES}: not a tool definition file", fix,
                       required=True)]
    return [_check("tracker.reference_rom", OK, f"reference tool ROM {path} ({size} bytes): "
                   "the tip is measured relative to the tool on the robot's base")]

"""``tdcr sim``: the emulated rig in its own process, on the same wire protocols as the real one.

Four emulated EPOS4 drives on a CAN bus (``--bus``: a python-can-remote server on 127.0.0.1, or
vcan) and an emulated NDI tracker on a pseudo-terminal and, as a Vega on Ethernet, over TCP on
127.0.0.1 (``--tracker-tcp PORT``; by default a free port), both connected to one simulated rig
(plant, actuation, tracker model; ``simulator.rig_sim``). The pty and the TCP port are two
cables to one tracker (``simulator.ndi_emulator``: one TCP client at a time).

Clocks:

* ``--lockstep``: every SYNC advances simulated time by one control cycle (1 / loop.rate_hz), so
  a run is deterministic and as fast as the controller drives it. The tracker emulator answers
  with the frames available at the simulated time.
* real time (default): a thread steps the rig at 1 kHz against the monotonic clock; SYNC only
  exchanges targets and positions. The emulated rig stands for hardware that no process of the
  lab PC can starve, so in real time the simulator asks for SCHED_FIFO (``--rt-priority``,
  default :data:`SIM_RT_PRIORITY`, below the control loop's ``loop.rt_priority``) for all its
  threads (the plant clock, the drives, the tracker, the served bus); where the kernel refuses
  it says so on stderr and runs at normal priority. Measured on a loaded 2-vCPU VM: without it
  the simulator's TPDO replies stalled for up to 80 ms and ``tdcr run`` stopped on a lost TPDO.

The drives follow their ``target_counts`` only while operation enabled; otherwise the module
holds where it is. Prints ``READY bus=URL pty=PATH tcp=tcp://127.0.0.1:PORT lockstep=0|1`` on
stdout when both are up;
SIGTERM or Ctrl-C stops it. Faults can be injected through stdin (``FaultInjector``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import heapq
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from controller.rig_config import RigConfig, load_rig, overrides_from_assignments
from simulator.child_process import ChildService
from simulator.epos4_emulator import Epos4EmulatorGroup
from simulator.ndi_emulator import NdiEmulator
from simulator.rig_sim import SimulatedRig
from simulator.tracker_model import TrackerFrame
from simulator.truth_log import TruthLog, TruthLogError

__all__ = ["SIM_RT_PRIORITY", "FaultInjector", "SimBridge", "SimProcess", "main", "rig_on_sim"]

#: SCHED_FIFO priority of a real-time ``tdcr sim`` (the control loop's default is 50)
SIM_RT_PRIORITY = 40


class _LockedFrames:
    """The tracker model as the NDI emulator's frame source, read under the rig's lock.

    ``hide_until_s``: until this simulated time the marker is reported missing (occluded);
    ``hide_ref_until_s``: the same for the reference tool on the robot's base;
    ``outliers_until_s``: until then every frame is displaced by ``outlier_mm`` in a direction
    of its own (a burst of reflections: the frame number seeds it, so lockstep runs repeat).
    """

    def __init__(self, sim: SimulatedRig, lock: threading.RLock) -> None:
        self._sim = sim
        self._lock = lock
        self.hide_until_s = -1.0
        self.hide_ref_until_s = -1.0
        self.outliers_until_s = -1.0
        self.outlier_mm = 0.0

    def latest(self, t_s: float) -> TrackerFrame | None:
        with self._lock:
            frame = self._sim.tracker.latest(t_s)
        if frame is not None and frame.t_s < self.hide_until_s:
            nan = np.full(3, np.nan)
            frame = dataclasses.replace(frame, visible=False, position_mm=nan,
                                        quaternion=np.full(4, np.nan), error_mm=math.nan)
        elif frame is not None and frame.t_s < self.outliers_until_s and frame.visible:
            u = np.random.default_rng(int(frame.frame_number)).normal(size=3)
            frame = dataclasses.replace(
                frame, position_mm=frame.position_mm + self.outlier_mm * u / np.linalg.norm(u))
        ref = frame.reference if frame is not None else None
        if ref is not None and ref.t_s < self.hide_ref_until_s:
            frame = dataclasses.replace(frame, reference=dataclasses.replace(
                ref, visible=False, position_mm=np.full(3, np.nan),
                quaternion=np.full(4, np.nan), error_mm=math.nan))
        return frame


class FaultInjector:
    """Commands on the simulator's stdin, one per line, for fault tests and demos.

    ``hide SECONDS`` (marker occluded), ``corrupt N`` (the next N tracking replies damaged),
    ``fault NODE CODE`` (drive NODE enters FAULT with EMCY CODE, hex), ``mute NODE`` (drive NODE
    stops its heartbeat), ``unplug`` (the tracker's lines go away, as when its USB or Ethernet
    cable is pulled: the pty is closed, the TCP client's connection closed and the port refuses
    connections), ``replug`` (they come back: a new pty, the ``--pty-link`` moved to it, as udev
    moves ``/dev/serial/by-id``, and the same TCP port; the tracker itself kept tracking),
    ``outliers SECONDS MM`` (for SECONDS every frame is off by MM in a direction of its own),
    ``kill-bus`` (the CAN transport goes away: every client of the served bus disconnected and
    the server closed; in lockstep the rig's clock then runs on in real time, as hardware does,
    so the drives' heartbeat consumers notice), ``reboot NODE`` (drive NODE resets: boot-up
    message, pre-operational, its PDO mapping back to the defaults), ``jam NODE`` (module NODE
    stops following its target, as a blocked spindle: the drive's following-error check
    trips), ``stall MS`` (the whole rig freezes for MS ms: no frame, no SYNC answered),
    ``status`` (each drive's CiA 402 state and NMT state, ``OK status 1:STATE/NMT ...``),
    ``hide-ref SECONDS`` (the reference tool on the robot's base occluded) and
    ``camera DX DY DZ RZ_DEG`` (the camera moves by DX, DY, DZ mm along its own axes and turns
    by RZ_DEG degrees about its viewing axis: every tool's pose in the tracker frame changes,
    the robot does not move; ``TrackerModel.move_camera``).

    ``at T_S COMMAND`` runs COMMAND (one of :data:`SCHEDULABLE`) at the first rig step whose
    simulated time (the truth log's ``t_s``) reaches T_S: in lockstep at that SYNC, whatever the
    wall clock does, so a fault lands at the same point of every run. It is checked when it is
    scheduled, acknowledged at once, and reported on stderr when it runs
    (``tdcr sim: at t=T: OK COMMAND``). The commands that close lines or block (``unplug``,
    ``replug``, ``kill-bus``, ``stall``) and ``status`` are sent when they are meant.
    Each line is acknowledged with ``OK <line>`` or ``ERR <why>`` on stdout.
    """

    #: the commands ``at`` may schedule: they only set the rig's state (run under its lock)
    SCHEDULABLE = ("hide", "corrupt", "fault", "mute", "reboot", "jam", "outliers", "hide-ref",
                   "camera")

    def __init__(self, sim: SimulatedRig, group: Epos4EmulatorGroup, frames: _LockedFrames,
                 ndi: NdiEmulator, bridge: SimBridge | None = None, server: object = None,
                 pty_link: str | None = None) -> None:
        self.sim = sim
        self.group = group
        self.frames = frames
        self.ndi = ndi
        self.bridge = bridge
        self.server = server
        self.pty_link = pty_link
        self._corrupt_left = 0
        self._due: list[tuple[float, int, str, Callable[[], str | None]]] = []  # a heap
        self._seq = 0
        if bridge is not None:
            bridge.on_step = self.run_due

    def handle(self, line: str) -> str:
        """One command line: its answer (``OK ...`` or ``ERR ...``)."""
        words = line.split()
        try:
            if words and words[0] == "at":
                return self._schedule(line, words[1:])
            reply = self._action(words)()
        except (IndexError, ValueError, KeyError) as exc:
            return f"ERR {line.strip()}: {exc}"
        return reply or f"OK {line.strip()}"

    def _schedule(self, line: str, words: list[str]) -> str:
        t_s = float(words[0])
        if not (math.isfinite(t_s) and t_s >= 0.0):
            raise ValueError("T_S must be a finite simulated time >= 0 (s)")
        if len(words) < 2 or words[1] not in self.SCHEDULABLE:
            what = repr(words[1]) if len(words) > 1 else "no command"
            raise ValueError(f"{what} cannot be scheduled; at T_S takes one of "
                             f"{', '.join(self.SCHEDULABLE)}")
        action = self._action(words[1:])  # checked now, not when it is due
        with self.group.lock:
            heapq.heappush(self._due, (t_s, self._seq, " ".join(words[1:]), action))
            self._seq += 1
        return f"OK {line.strip()}"

    def run_due(self) -> None:
        """Run the scheduled commands whose time has come (called after every rig step, with
        the rig's lock held; cheap when none is due)."""
        while self._due and self._due[0][0] <= self.sim.t_s:
            _, _, text, action = heapq.heappop(self._due)
            try:
                reply = action() or f"OK {text}"
            except (IndexError, ValueError, KeyError) as exc:
                reply = f"ERR {text}: {exc}"
            print(f"tdcr sim: at t={self.sim.t_s:.3f}: {reply}", file=sys.stderr, flush=True)

    def _action(self, words: list[str]) -> Callable[[], str | None]:
        """The command ``words`` checked and bound: a call carries it out (None: ``OK``)."""
        cmd = words[0]
        if cmd in ("hide", "hide-ref"):
            seconds = float(words[1])
            attr = "hide_until_s" if cmd == "hide" else "hide_ref_until_s"
            return lambda: setattr(self.frames, attr, self.sim.t_s + seconds)
        if cmd == "corrupt":
            n = int(words[1])
            if n < 1:
                raise ValueError("N must be >= 1")
            return lambda: self._corrupt(n)
        if cmd == "fault":
            node, code = self.group[int(words[1])], int(words[2], 16)
            return lambda: node.inject_fault(code)
        if cmd == "mute":
            node = self.group[int(words[1])]
            return lambda: setattr(node, "heartbeat_muted", True)
        if cmd == "unplug":
            return self.ndi.close
        if cmd == "replug":
            return self._replug
        if cmd == "kill-bus":
            return self._kill_bus
        if cmd == "reboot":
            node = self.group[int(words[1])]

            def reboot() -> None:
                with self.group.lock:
                    node.boot()
            return reboot
        if cmd == "jam":
            node = self.group[int(words[1])]
            if self.bridge is None:
                raise ValueError("no rig bridge to jam")
            index = self.group.nodes.index(node)
            return lambda: self.bridge.jammed.add(index)  # type: ignore[union-attr]
        if cmd == "stall":
            ms = float(words[1])
            if not 0 < ms <= 60_000:
                raise ValueError("MS must be in (0, 60000]")

            def stall() -> None:
                with self.group.lock:  # the drives, the plant and the tracker's frames
                    time.sleep(ms / 1000.0)
            return stall
        if cmd == "status":
            return lambda: "OK status " + " ".join(
                f"{n.id}:{n.state.name}/{n.nmt_state:#04x}" for n in self.group.nodes)
        if cmd == "outliers":
            seconds, mm = float(words[1]), float(words[2])
            if not (seconds > 0 and mm > 0):
                raise ValueError("SECONDS and MM must be > 0")
            return lambda: self._outliers(seconds, mm)
        if cmd == "camera":
            if len(words) != 5:
                raise ValueError("camera DX DY DZ RZ_DEG: three mm and one degree")
            move = [float(w) for w in words[1:]]
            if not all(math.isfinite(v) for v in move):
                raise ValueError("the move must be finite")

            def camera() -> None:
                with self.group.lock:  # between two plant steps, as the frames are sampled
                    self.sim.tracker.move_camera(move[:3], move[3])
            return camera
        raise ValueError(f"unknown command {cmd!r}")

    def _corrupt(self, n: int) -> None:
        self.ndi.corrupt_every = 1
        self._corrupt_left = self.ndi.counters["tracking_replies"] + n

    def _outliers(self, seconds: float, mm: float) -> None:
        self.frames.outlier_mm = mm
        self.frames.outliers_until_s = self.sim.t_s + seconds

    def _replug(self) -> str:
        try:
            pty = self.ndi.start()
        except OSError as exc:  # the TCP port was taken meanwhile
            return f"ERR replug: {exc}"
        if self.pty_link:
            _link(pty, self.pty_link)
        tcp = f" tcp={self.ndi.tcp_url}" if self.ndi.tcp_url else ""
        return f"OK replug pty={pty}{tcp}"

    def _kill_bus(self) -> None:
        server = self.server
        if server is None:
            raise ValueError("the bus is not served by this simulator (--bus given)")
        server.drop_clients()
        server.shutdown()
        server.server_close()
        if self.bridge is not None and self.bridge.lockstep:
            self.bridge.lockstep = False  # no SYNC will come: time runs on for the hardware
            self.bridge.start_realtime()

    def poll(self) -> None:
        """End a burst of corrupted replies once it has been served."""
        if self._corrupt_left and self.ndi.counters["tracking_replies"] >= self._corrupt_left:
            self.ndi.corrupt_every = 0
            self._corrupt_left = 0

    def serve_stdin(self, stop: threading.Event) -> None:
        for line in sys.stdin:
            if stop.is_set():
                return
            if line.strip():
                print(self.handle(line), flush=True)


class SimBridge:
    """Couples the emulated drives to the simulated rig (called with the group's lock held)."""

    def __init__(self, rig: RigConfig, sim: SimulatedRig, group: Epos4EmulatorGroup,
                 lockstep: bool, truth: TruthLog | None = None) -> None:
        self.rig = rig
        self.sim = sim
        self.group = group
        self.lockstep = lockstep
        self.truth = truth
        self.cycle_s = 1.0 / rig.loop.rate_hz
        self.counts_per_mm = rig.drives.counts_per_mm
        self._targets = np.zeros(4)
        self.jammed: set[int] = set()  # modules (0-3) whose spindle no longer turns
        self.syncs = 0
        #: called after every rig step with the lock held (``FaultInjector.run_due``)
        self.on_step: Callable[[], None] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.publish()

    def on_sync(self) -> None:
        """SYNC: take the drives' targets, advance the rig in lockstep, hand back positions."""
        self.take_targets()
        if self.lockstep:
            self.sim.advance(self.cycle_s)
            if self.on_step is not None:
                self.on_step()
        self.publish()
        self.syncs += 1
        if self.truth is not None:
            self._record_truth()

    def _record_truth(self) -> None:
        """The SYNC's truth, with the counts its TPDOs are about to report."""
        st = self.sim.plant.state
        marker_T = self.sim.tracker.marker_in_tracker(st.tip_mm, st.tip_R)
        counts = [node.actual_counts for node in self.group.nodes]
        self.truth.record(self.sim.t_s, self.syncs, counts, st.tip_mm, marker_T, st.tensions_n)

    def take_targets(self) -> None:
        pos = self.sim.actuators.positions_mm
        for i, node in enumerate(self.group.nodes):
            self._targets[i] = (node.target_counts / self.counts_per_mm
                                if node.enabled and i not in self.jammed else pos[i])
        self.sim.set_targets_mm(self._targets)

    def publish(self) -> None:
        act = self.sim.actuators
        counts = act.encoder_counts()
        cur = act.currents_a
        vel = act.velocities_mm_s
        for i, node in enumerate(self.group.nodes):
            node.actual_counts = int(counts[i])
            node.actual_current_ma = round(cur[i] * 1000.0)
            node.actual_velocity = round(vel[i] * self.counts_per_mm)

    # ---- real-time clock

    def start_realtime(self) -> None:
        """Step the rig against the monotonic clock in a thread."""
        self._thread = threading.Thread(target=self._run_realtime, name="sim-clock", daemon=True)
        self._thread.start()

    def _run_realtime(self) -> None:
        step = self.sim.step_s
        t0 = time.monotonic() - self.sim.t_s
        while not self._stop.is_set():
            due = t0 + self.sim.t_s + step
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            with self.group.lock:
                self.sim.step()
                if self.on_step is not None:
                    self.on_step()
                self.publish()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)


def main(argv: list[str] | None = None) -> int:
    """CLI of ``tdcr sim`` / ``python -m simulator.sim_process``."""
    from firmware_bridge.transport import open_bus_from_url, serve_remote_in_thread

    p = argparse.ArgumentParser("tdcr sim", description="the emulated rig (drives + tracker)")
    p.add_argument("--rig", help="rig file (default: the shipped example rig)")
    p.add_argument("--bus", help="bus URL (remote://127.0.0.1:PORT, socketcan://vcan0); "
                                 "default: serve a remote bus on 127.0.0.1 here")
    p.add_argument("--port", type=int, default=0,
                   help="port of the served remote bus (default: any free port)")
    p.add_argument("--lockstep", action="store_true", help="advance time by one cycle per SYNC")
    p.add_argument("--pty-link", help="also make this symlink to the tracker's pty")
    p.add_argument("--tracker-tcp", type=int, default=0, metavar="PORT",
                   help="TCP port on 127.0.0.1 where the tracker is also served, as an NDI Vega "
                        "on Ethernet ([tracker] port = \"tcp://127.0.0.1:PORT\"; default 0: a "
                        "free port, printed on the READY line)")
    p.add_argument("--second-tool", action="store_true",
                   help="a second tool in view: a tracked pointer on the bench, 150 mm beside "
                        "the robot's base, on the tracker's first port handle")
    p.add_argument("--truth-log", type=Path, metavar="PATH",
                   help="write what only the simulator knows (true tip, marker, tensions, "
                        "encoder counts) per SYNC to this new CSV file (simulator.truth_log)")
    p.add_argument("--rt-priority", type=int, default=SIM_RT_PRIORITY, metavar="N",
                   help="real time only: SCHED_FIFO priority of the simulator's threads "
                        f"(default {SIM_RT_PRIORITY}; 0: normal scheduling)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a rig value for this simulator only, e.g. "
                        "plant.payload_g=50, plant.payload_mode=pulley, plant.tracker.seed=2 "
                        "(repeatable)")
    args = p.parse_args(argv)
    if not 0 <= args.tracker_tcp <= 65535:
        p.error(f"--tracker-tcp {args.tracker_tcp}: a port must be in 0..65535 (0: a free one)")
    rig = load_rig(args.rig, overrides=overrides_from_assignments(args.set))
    try:
        truth = TruthLog(args.truth_log) if args.truth_log is not None else None
    except TruthLogError as exc:
        print(f"tdcr sim: {exc}", file=sys.stderr, flush=True)
        return 2
    sys.setswitchinterval(0.0005)
    gc.disable()  # until everything is built: then freeze it (below)
    if not args.lockstep and args.rt_priority > 0:
        _realtime_priority(args.rt_priority)

    server = None
    url = args.bus
    if url is None:
        server, url = serve_remote_in_thread(args.port)
    # Serving the bus here, the drives are the hub's in-process client: a frame crosses one
    # socket, not two, and is handled in the hub thread that read it (a lockstep cycle took
    # about half the time, measured with benchmarks/lockstep_cycle.py).
    bus = server.local_bus() if server is not None else open_bus_from_url(url, rig.bus.bitrate)
    sim = SimulatedRig(rig)
    # in lockstep the drives' timers (heartbeat producer and consumer) run on simulated time
    clock = (lambda: sim.t_s) if args.lockstep else time.monotonic
    group = Epos4EmulatorGroup(bus, rig.drives.node_ids, clock=clock)
    if server is not None:
        bus.receiver = group.handle
    bridge = SimBridge(rig, sim, group, args.lockstep, truth)
    group.on_sync = bridge.on_sync
    frames = _LockedFrames(sim, group.lock)
    pointer = None
    if args.second_tool:
        b = rig.plant.tracker.base_in_tracker_mm
        pointer = (b[0] + 150.0, b[1] + 80.0, b[2])
    ndi = NdiEmulator(frames, clock=lambda: sim.t_s, second_tool_mm=pointer,
                      tcp_port=args.tracker_tcp)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        group.start()
        try:
            pty = ndi.start()
        except OSError as exc:  # the TCP port is taken
            print(f"tdcr sim: cannot serve the tracker on 127.0.0.1:{args.tracker_tcp}: {exc}",
                  file=sys.stderr, flush=True)
            return 2
        if args.pty_link:
            _link(pty, args.pty_link)
        # Everything the simulator keeps exists now (its modules, the plant, the emulators,
        # the served bus): move it out of the collector's reach. Left in, a full collection
        # walks ~120k objects, holding the GIL for 30-75 ms (measured), and no TPDO goes out
        # meanwhile: a real-time controller counts that as a lost drive (tpdo_timeout_cycles).
        gc.collect()
        gc.freeze()
        gc.enable()
        if not args.lockstep:
            bridge.start_realtime()
        injector = FaultInjector(sim, group, frames, ndi, bridge, server, args.pty_link)
        threading.Thread(target=injector.serve_stdin, args=(stop,), name="sim-commands",
                         daemon=True).start()
        print(f"READY bus={url} pty={pty} tcp={ndi.tcp_url} lockstep={int(args.lockstep)}",
              flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            while not stop.wait(0.05):
                injector.poll()
    finally:
        bridge.stop()
        group.stop()
        ndi.close()
        bus.shutdown()
        if truth is not None:
            with group.lock:  # no SYNC records into it while it closes
                bridge.truth = None
            truth.close()
        if args.pty_link:
            with contextlib.suppress(OSError):
                os.unlink(args.pty_link)
        if server is not None:
            with contextlib.suppress(Exception):
                server.shutdown()
    print(f"STOPPED t={sim.t_s:.3f} syncs={bridge.syncs}", file=sys.stderr, flush=True)
    return 0


def _link(target: str, link: str) -> None:
    """Point the symlink ``link`` at ``target`` (replaced in one rename: never missing)."""
    tmp = f"{link}.new"
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    os.symlink(target, tmp)
    os.replace(tmp, link)


def _realtime_priority(priority: int) -> None:
    """SCHED_FIFO at ``priority`` for this (main) thread, before any other thread starts: the
    threads it starts inherit it. A refusal is printed to stderr; the simulator goes on."""
    from controller.loop.realtime import hold_cpu_wakeup_latency, realtime_setup

    rep = realtime_setup(priority=priority, lock_memory=False, warn=False,
                         switch_interval_s=None)
    # the rig it stands for answers within microseconds: no CPU may doze off meanwhile
    latency = hold_cpu_wakeup_latency()
    for msg in (*rep.problems, *([latency] if latency else [])):
        print(f"tdcr sim: {msg}", file=sys.stderr, flush=True)


class SimProcess(ChildService):
    """``tdcr sim`` in its own process for tests and the demo; a context manager.

    ``bus``, ``pty`` and ``tcp`` (the tracker as a Vega, ``tcp://127.0.0.1:PORT``) are read from
    its READY line; on exit it gets SIGTERM (then SIGKILL).
    """

    def __init__(self, *args: str, ready_timeout_s: float = 60.0) -> None:
        super().__init__("simulator.sim_process", args, "READY ", ready_timeout_s)
        self.bus = ""
        self.pty = ""
        self.tcp = ""
        self.lockstep = "--lockstep" in args
        #: the rig file it was started with ("": the shipped one)
        self.rig = args[args.index("--rig") + 1] if "--rig" in args[:-1] else ""

    def __enter__(self) -> SimProcess:
        self.stdin_pipe = True
        fields = dict(kv.split("=", 1) for kv in self.start().split()[1:])
        self.bus, self.pty, self.tcp = fields["bus"], fields["pty"], fields["tcp"]
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def command(self, line: str, timeout_s: float = 10.0) -> str:
        """Send a fault-injection command (see ``FaultInjector``); returns its answer line."""
        return self.request(line, timeout_s)


@contextlib.contextmanager
def rig_on_sim(sp: SimProcess, rig: RigConfig, *, shutdown: bool = False) -> Iterator[tuple]:
    """(drives, tracker client, the tools' port handles: a ``ToolHandles``) on the running
    simulator ``sp``, the client side over the real transports: the drives brought up and
    enabled, the tracker connected. On exit the tracker is closed and the bus shut down;
    ``shutdown``: the drives are quick-stopped and disabled first (otherwise the caller does it
    when it wants a clean stop)."""
    from firmware_bridge.epos4 import Epos4Drives
    from firmware_bridge.ndi.client import connect_from_rig
    from firmware_bridge.transport import open_bus_from_url, shutdown_bus

    bus = open_bus_from_url(sp.bus, rig.bus.bitrate)
    client = None
    drives = None
    try:
        drives = Epos4Drives(bus, rig, lockstep=sp.lockstep)
        drives.bring_up()
        client, tools = connect_from_rig(rig, port=sp.pty)
        yield drives, client, tools
    finally:
        if shutdown and drives is not None:
            drives.shutdown()
        if drives is not None:
            drives.stop_heartbeat()
        if client is not None:
            client.close()
        shutdown_bus(bus)


if __name__ == "__main__":
    raise SystemExit(main())

"""Targets streamed over OpenIGTLink: ``tdcr run --igtl`` on a real-time ``tdcr sim``, learning.

``python -m benchmarks.igtl [--stream-s 180] [--bundle B] [--lockstep] [--json PATH]``
calibrates once (``tdcr calibrate`` on a lockstep simulator, unless a bundle is given), starts
``tdcr sim`` in real time (``--lockstep``: lockstep) with its truth log and ``tdcr run --bundle
B --igtl PORT`` against it, then streams a 3:2 Lissajous target (80 x 60 mm, 40 s a figure) at
50 Hz from a client in this process: pyigtl's codec (``pyigtl.messages``) on a plain socket
with its own reader thread, so that every message is timestamped as it arrives (pyigtl's
client keeps only the newest message of each device). Then it stops streaming and times the
watchdog. It prints, beside their references:

* ``latency_ms``: from sending a target to receiving the first frame of the tick that
  commanded it (its ``TargetToBase`` echo, sent with that tick's ``TipToBase``): the round trip
  client -> server thread -> the loop's tick -> the publisher -> the client;
* ``tracking_lag_ms``: how far in time the tip (``TipToBase``) trails the streamed path (the
  shift that brings them closest), the robot's own response on top of the latency;
* ``mvdpe_before_mm`` / ``mvdpe_after_mm``: the controller's judgement (a segment: a pool's
  worth of points, the target in force against the filtered tip) of the first segment, and of
  the last whole figure (``FIGURE_S``: the last two segments, each half a figure, whose errors
  differ by the half), and ``true_mvdpe_after_mm``: the simulator's true tip against the same
  targets over that figure (joined afterwards from the truth log; the run never sees it);
* ``watchdog_ms``: from the last target sent to the ``Mode`` STRING ``STOPPING`` (the
  watchdog's stop; ``igtl.timeout_s`` of it is the wait by design).
"""

from __future__ import annotations

import bisect
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pyigtl.messages import MessageBase, TransformMessage

from benchmarks.faults import bench_rig, calibrate
from benchmarks.report import machine_info, parser, print_rows, write_json
from controller.records.run_log import read_run_log
from controller.rig_config import load_rig
from simulator.sim_process import SimProcess
from simulator.truth_log import read_truth_log, true_tips_for_run_log

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 50.0  # targets per second
FIGURE_S = 40.0  # one Lissajous figure
MVDPE_GOAL_MM = 1.0  # after learning (issue 20)
ECHO_WITHIN_S = 1.0  # a target's echo comes this soon or not at all


def lissajous(t_s: float) -> tuple[float, float]:
    """The streamed path: 3:2 Lissajous, 80 x 60 mm, ``FIGURE_S`` per figure (mm, frame B)."""
    w = 2.0 * math.pi / FIGURE_S
    return 40.0 * math.sin(3.0 * w * t_s), 30.0 * math.sin(2.0 * w * t_s)


class Client:
    """A streaming client: pyigtl's messages on a socket; a reader thread timestamps each
    received message (``time.monotonic``) and keeps them all."""

    def __init__(self, port: int, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.sock.settimeout(0.5)
        self.received: list[tuple[float, str, Any]] = []  # (arrival s, device, message)
        self._stop = False
        self._thread = threading.Thread(target=self._read, name="igtl-bench-client",
                                        daemon=True)
        self._thread.start()

    def _recv(self, n: int) -> bytes:
        data = b""
        while len(data) < n and not self._stop:
            try:
                chunk = self.sock.recv(n - len(data))
            except TimeoutError:
                continue
            if not chunk:
                raise ConnectionError("the server closed the connection")
            data += chunk
        return data

    def _read(self) -> None:
        try:
            while not self._stop:
                header = self._recv(MessageBase.IGTL_HEADER_SIZE)
                if self._stop:
                    return
                now = time.monotonic()
                fields = MessageBase.parse_header(header)
                body = self._recv(fields["body_size"])
                msg = MessageBase.create_message(fields["message_type"])
                if msg:
                    msg.unpack(fields, body)
                    self.received.append((now, msg.device_name, msg))
        except (OSError, ConnectionError):
            return

    def send_target(self, x: float, y: float) -> float:
        m = np.eye(4)
        m[0, 3], m[1, 3] = x, y
        data = TransformMessage(m, device_name="Target").pack()
        t = time.monotonic()
        self.sock.sendall(data)
        return t

    def close(self) -> None:
        self._stop = True
        self._thread.join(2.0)
        self.sock.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stream(client: Client, proc: subprocess.Popen, stream_s: float) -> list[tuple[float, float,
                                                                                   float]]:
    """Stream the path for ``stream_s`` s of wall time; the targets sent (send time, x, y)."""
    sent: list[tuple[float, float, float]] = []
    t0 = time.monotonic()
    k = 0
    while True:
        due = t0 + k / RATE_HZ
        now = time.monotonic()
        if now - t0 >= stream_s:
            return sent
        if proc.poll() is not None:
            raise SystemExit(f"benchmarks.igtl: tdcr run exited {proc.returncode} mid-stream:\n"
                             f"{proc.communicate()[1][-3000:]}")
        if due > now:
            time.sleep(due - now)
        x, y = lissajous(k / RATE_HZ)
        try:
            sent.append((client.send_target(x, y), x, y))
        except OSError as exc:  # the run closed its server: it stopped
            proc.wait(timeout=60)
            raise SystemExit(f"benchmarks.igtl: the connection failed ({exc}); tdcr run exited "
                             f"{proc.returncode}:\n{proc.communicate()[1][-3000:]}") from None
        k += 1


def latencies_ms(sent: list[tuple[float, float, float]],
                 received: list[tuple[float, str, Any]]) -> np.ndarray:
    """Per target: send -> arrival of the first TargetToBase with its position after it was
    sent, within ``ECHO_WITHIN_S`` (ms); targets the loop skipped (two in one tick: the newer
    won; the approach) have none. The path repeats, so an echo is looked for after the send
    only, and not a figure later."""
    echoes: dict[tuple[float, float], list[float]] = {}
    for t, dev, m in received:
        if dev == "TargetToBase":
            key = (round(float(m.matrix[0, 3]), 3), round(float(m.matrix[1, 3]), 3))
            echoes.setdefault(key, []).append(t)
    out = []
    for ts, x, y in sent:
        times = echoes.get((round(x, 3), round(y, 3)), [])
        i = bisect.bisect_left(times, ts)
        if i < len(times) and times[i] - ts <= ECHO_WITHIN_S:
            out.append(1e3 * (times[i] - ts))
    return np.array(out)


def tracking_lag_ms(sent: list[tuple[float, float, float]],
                    received: list[tuple[float, str, Any]]) -> tuple[float, float]:
    """The time shift (ms) that brings the received tip closest to the streamed path, and the
    mean distance there (mm)."""
    tips = np.array([(t, m.matrix[0, 3], m.matrix[1, 3]) for t, dev, m in received
                     if dev == "TipToBase"])
    path = np.array(sent)
    best = (math.nan, math.inf)
    for lag in np.arange(0.0, 1.0, 0.005):
        tx = np.interp(tips[:, 0] - lag, path[:, 0], path[:, 1], left=np.nan, right=np.nan)
        ty = np.interp(tips[:, 0] - lag, path[:, 0], path[:, 2], left=np.nan, right=np.nan)
        d = np.nanmean(np.hypot(tips[:, 1] - tx, tips[:, 2] - ty))
        if d < best[1]:
            best = (1e3 * lag, float(d))
    return best


def true_last_segment(out: Path, truth_path: Path, rig, segment_s: float) -> dict[str, float]:
    """Over the last ``segment_s`` of the trajectory clock (before the watchdog's hold), every
    0.2 s: the target in force (run log's desired) against the filtered and the true tip
    (mm)."""
    log = read_run_log(out / "run_log.csv")
    tips = true_tips_for_run_log(log, read_truth_log(truth_path), rig.drives.counts_per_mm)
    t = log["traj_t_s"]
    ok = np.isfinite(t) & np.isfinite(log["desired_x_mm"])
    end = float(np.max(t[ok])) - rig.igtl.timeout_s  # the watchdog's wait: a held target
    rows = np.flatnonzero(ok & (t > end - segment_s) & (t <= end))[::50]  # 250 Hz: every 0.2 s
    want = np.column_stack([log["desired_x_mm"][rows], log["desired_y_mm"][rows]])
    est = np.column_stack([log["filtered_x_mm"][rows], log["filtered_y_mm"][rows]])
    true = tips[rows, :2]
    return {"mvdpe_mm": float(np.nanmean(np.hypot(*(est - want).T))),
            "true_mvdpe_mm": float(np.nanmean(np.hypot(*(true - want).T))),
            "points": len(rows)}


def run_igtl(work: Path, stream_s: float, bundle: Path | None, lockstep: bool,
             sets: list[str] | None = None) -> dict[str, Any]:
    """Calibrate (unless ``bundle``), stream for ``stream_s``; the JSON document. ``sets``:
    ``tdcr run --set`` overrides (``SECTION.KEY=VALUE``)."""
    rig_path = bench_rig(work, lockstep)
    rig = load_rig(rig_path)
    if bundle is None:
        print("calibrating once (tdcr calibrate on tdcr sim --lockstep) ...", file=sys.stderr,
              flush=True)
        bundle = calibrate(work, rig_path)
    out, truth = work / "run", work / "run.truth.csv"
    port = free_port()
    mode = ["--lockstep"] if lockstep else []
    with SimProcess(*mode, "--rig", str(rig_path), "--truth-log", str(truth)) as sp:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tdcr.cli", "run", "--rig", str(rig_path), "--bundle",
             str(bundle), "--igtl", str(port), "--bus", sp.bus, "--tracker-port", sp.pty,
             *mode, *(a for kv in sets or () for a in ("--set", kv)), "--quiet", "--out",
             str(out)],
            cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
        client = Client(port)
        try:
            print(f"streaming the Lissajous target for {stream_s:g} s ...", file=sys.stderr,
                  flush=True)
            sent = stream(client, proc, stream_s)
            last_sent = sent[-1][0]
            _, stderr = proc.communicate(timeout=120)
        finally:
            client.close()
            if proc.poll() is None:
                proc.kill()
    summary = json.loads((out / "summary.json").read_text())
    stops = [t for t, dev, m in client.received if dev == "Mode" and m.string == "STOPPING"]
    lat = latencies_ms(sent, client.received)
    lag, lag_mm = tracking_lag_ms(sent, client.received)
    segs = summary["loops"]
    seg_s = summary["segment_points"] * 0.2
    per_figure = max(1, round(FIGURE_S / seg_s))  # segments of one figure
    last = true_last_segment(out, truth, rig, per_figure * seg_s)
    after = segs[-per_figure:]
    tips_sent = sum(1 for _, dev, _ in client.received if dev == "TipToBase")
    return {
        "machine": machine_info(), "lockstep": lockstep, "stream_s": stream_s,
        "rig_overrides": list(sets or ()),
        "rate_hz": RATE_HZ, "exit_code": proc.returncode, "stop": summary["stop"],
        "latency_ms": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                       "targets_echoed": len(lat)},
        "tracking_lag_ms": lag, "tracking_lag_mvdpe_mm": lag_mm,
        "segments": [{"segment": r["loop"], "mvdpe_mm": r["mvdpe_mm"],
                      "rmvdpe_pct": r["rmvdpe_pct"], "mode_after": r["mode_after"]}
                     for r in segs],
        "mvdpe_before_mm": segs[0]["mvdpe_mm"] if segs else math.nan,
        "mvdpe_after_mm": (float(np.mean([r["mvdpe_mm"] for r in after])) if after
                           else math.nan),
        "mvdpe_last_segment_mm": segs[-1]["mvdpe_mm"] if segs else math.nan,
        "last_figure_resampled": last,
        "true_mvdpe_after_mm": last["true_mvdpe_mm"],
        "application_mode_reached": summary["application_mode_reached"],
        "watchdog_ms": 1e3 * (stops[0] - last_sent) if stops else math.nan,
        "watchdog_timeout_s": rig.igtl.timeout_s,
        "targets_sent": len(sent),
        "targets_received": summary["igtl"]["targets_received"],
        "targets_taken": summary["igtl"]["targets_taken"],
        "transforms_sent": summary["igtl"]["transforms_sent"],
        "tip_transforms_received": tips_sent,
        "stderr_tail": stderr[-2000:] if proc.returncode not in (0, 3) else "",
    }


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--stream-s", type=float, default=180.0,
                   help="seconds of streamed targets (default 180: 9 segments of 20 s)")
    p.add_argument("--bundle", type=Path, help="use this calibration bundle (skip calibrating)")
    p.add_argument("--lockstep", action="store_true", help="against tdcr sim --lockstep")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="a rig override for the run (tdcr run --set), repeatable")
    p.add_argument("--keep", type=Path, help="work in this folder and keep it (the run folder, "
                   "the truth log); default: a temporary one")
    args = p.parse_args(argv)
    bundle = args.bundle.resolve() if args.bundle else None
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        doc = run_igtl(args.keep.resolve(), args.stream_s, bundle, args.lockstep, args.set)
    else:
        with tempfile.TemporaryDirectory(prefix="tdcr-igtl-") as tmp:
            doc = run_igtl(Path(tmp), args.stream_s, bundle, args.lockstep, args.set)
    lat = doc["latency_ms"]
    rows = [
        ("target -> its tick's frame back, median / p99", f"{lat['median']:.1f} / "
         f"{lat['p99']:.1f} ms", "a tick (4 ms) + the publish period (17 ms)", ""),
        ("tip behind the streamed path", f"{doc['tracking_lag_ms']:.0f} ms "
         f"({doc['tracking_lag_mvdpe_mm']:.2f} mm there)", "-", ""),
        ("first segment MVDPE (before learning)", f"{doc['mvdpe_before_mm']:.2f} mm", "-", ""),
        ("last figure's MVDPE (tracker / true)", f"{doc['mvdpe_after_mm']:.2f} / "
         f"{doc['true_mvdpe_after_mm']:.2f} mm", f"<= {MVDPE_GOAL_MM:g} mm",
         "ok" if doc["mvdpe_after_mm"] <= MVDPE_GOAL_MM else "MISSED"),
        ("watchdog: last target -> STOPPING", f"{doc['watchdog_ms']:.0f} ms",
         f"igtl.timeout_s = {doc['watchdog_timeout_s']:g} s + a tick", ""),
        ("targets sent / received / taken", f"{doc['targets_sent']} / "
         f"{doc['targets_received']} / {doc['targets_taken']}", "-", ""),
        ("tip transforms sent / received", f"{doc['transforms_sent']} / "
         f"{doc['tip_transforms_received']}", "-", ""),
    ] + [(f"segment {r['segment']}", f"{r['mvdpe_mm']:.2f} mm ({r['rmvdpe_pct']:.2f} %)",
          "<= 1 % to switch", r["mode_after"]) for r in doc["segments"]]
    print_rows(f"tdcr run --igtl on tdcr sim ({'lockstep' if args.lockstep else 'real time'})"
               f": stop {doc['stop']['reason']}, exit {doc['exit_code']}", rows)
    write_json(args.json, doc)
    return 0 if doc["mvdpe_after_mm"] <= MVDPE_GOAL_MM else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""What the run's CAN log (firmware_bridge.can_log) costs the control loop, and its writer thread.

    python -m benchmarks.can_log [--json PATH] [--calls 50000]

Per call, single producer thread, microseconds (median and p99): ``put`` (one frame into the
ring, the writer thread running and draining meanwhile), ``send`` and ``recv(0)`` of a
python-can virtual bus with and without the :class:`LoggedBus` wrapper (the difference is what
logging adds per frame in the tick), and from it the cost per tick at the rig's frames per
cycle. Writer thread: CPU time per frame formatted with python-can's CanutilsLogWriter and
written, and the share of one core that is at the rig's frame rate. ``can_log_counts`` (what
``tdcr report`` runs): lines per second.
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from benchmarks.report import atomic_write_json, machine_info, parser, per_call_us, print_rows


def _stats(us: np.ndarray) -> dict[str, float]:
    return {"us_median": float(np.median(us)), "us_p99": float(np.percentile(us, 99))}


def frames_per_tick(rig: Any) -> tuple[float, float]:
    """(sent, received) frames per control cycle of the rig: RPDO per drive + SYNC + the master
    heartbeat's share; TPDO1 per drive, TPDO2 every few SYNCs, the drives' heartbeats."""
    from firmware_bridge import pdo_frames as pf

    n = len(rig.drives.node_ids)
    cycle_ms = 1000.0 / rig.loop.rate_hz
    hb_share = cycle_ms / rig.drives.heartbeat_ms
    return n + 1 + hb_share, n + n / pf.CURRENT_EVERY_N_SYNC + n * hb_share


def measure(calls: int) -> dict[str, Any]:
    """Every figure of the benchmark."""
    from controller.rig_config import load_rig
    from firmware_bridge.can_log import CanLog, LoggedBus, can_log_counts

    rig = load_rig()
    res: dict[str, Any] = {}
    rpdo = can.Message(arbitration_id=0x201, data=bytearray(6), is_extended_id=False)
    with tempfile.TemporaryDirectory() as d:
        log = CanLog(Path(d) / "put.log", capacity=calls + 10)
        res["put"] = _stats(per_call_us(lambda: log.put(rpdo, True), calls))
        log.close()
        res["put_dropped"] = log.dropped

        # send / recv on a virtual bus, raw and wrapped (a peer bus makes send deliver)
        chan = f"bench-{time.monotonic_ns()}"
        ours = can.Bus(interface="virtual", channel=chan)
        peer = can.Bus(interface="virtual", channel=chan)
        log = CanLog(Path(d) / "bus.log", capacity=4 * calls + 10)
        wrapped = LoggedBus(ours, log)
        res["send_raw"] = _stats(per_call_us(lambda: ours.send(rpdo), calls))
        res["send_logged"] = _stats(per_call_us(lambda: wrapped.send(rpdo), calls))
        tpdo = can.Message(arbitration_id=0x181, data=bytearray(6), is_extended_id=False)
        for _ in range(2 * calls):
            peer.send(tpdo)
        res["recv_raw"] = _stats(per_call_us(lambda: ours.recv(0.0), calls))
        res["recv_logged"] = _stats(per_call_us(lambda: wrapped.recv(0.0), calls))
        ours.shutdown()
        peer.shutdown()
        log.close()

        # the writer: CPU time to format and write a full ring
        n = 4 * calls
        log = CanLog(Path(d) / "writer.log", capacity=n, write_interval_s=1.0,
                     fsync_interval_s=1.0)
        now = time.time() - 10.0  # old enough to be written at once
        for k in range(n):
            log.put(rpdo if k % 2 else tpdo, k % 2 == 1, now + k * 1e-5)
        cpu: dict[str, float] = {}

        def drain() -> None:
            t0 = time.thread_time()
            log._drain()
            cpu["s"] = time.thread_time() - t0

        t = threading.Thread(target=drain)
        t.start()
        t.join()
        log.close()
        res["writer_us_per_frame"] = cpu["s"] / n * 1e6
        t0 = time.perf_counter()
        counts = can_log_counts(Path(d) / "writer.log")
        res["counts_lines_per_s"] = counts["total"] / (time.perf_counter() - t0)
        assert counts["total"] == n, counts
    tx, rx = frames_per_tick(rig)
    res["frames_per_tick"] = {"tx": tx, "rx": rx}
    res["rate_hz"] = rig.loop.rate_hz
    add_tx = res["send_logged"]["us_median"] - res["send_raw"]["us_median"]
    add_rx = res["recv_logged"]["us_median"] - res["recv_raw"]["us_median"]
    res["added_us_per_sent_frame"] = add_tx
    res["added_us_per_received_frame"] = add_rx
    res["added_us_per_tick"] = tx * add_tx + rx * add_rx
    res["writer_core_share_pct"] = (100.0 * res["writer_us_per_frame"] * 1e-6 * (tx + rx)
                                    * rig.loop.rate_hz)
    return res


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=50000)
    args = p.parse_args(argv)
    res = measure(args.calls)
    budget_us = 1e6 / res["rate_hz"]
    rows = []
    for key in ("put", "send_raw", "send_logged", "recv_raw", "recv_logged"):
        rows.append((f"{key} median / p99 (us)",
                     f"{res[key]['us_median']:.2f} / {res[key]['us_p99']:.2f}",
                     "per frame", ""))
    fpt = res["frames_per_tick"]
    rows.append(("logging added per tick (us)", f"{res['added_us_per_tick']:.1f}",
                 f"{fpt['tx']:.2f} sent + {fpt['rx']:.2f} received frames; tick "
                 f"{budget_us:.0f} us", "yes" if res["added_us_per_tick"] < 0.02 * budget_us
                 else "no"))
    rows.append(("writer CPU per frame (us)", f"{res['writer_us_per_frame']:.1f}",
                 "background thread", ""))
    rows.append(("writer share of one core (%)", f"{res['writer_core_share_pct']:.1f}",
                 f"at {res['rate_hz']:g} Hz", "yes" if res["writer_core_share_pct"] < 10
                 else "no"))
    rows.append(("can_log_counts (lines/s)", f"{res['counts_lines_per_s']:.0f}",
                 "tdcr report", ""))
    print_rows("CAN log cost", rows)
    if args.json:
        atomic_write_json(args.json, {"machine": machine_info(), "calls": args.calls, **res})
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Wall time of one lockstep cycle on the emulated rig: what every lockstep test and experiment
pays per simulated control cycle (4 ms at 250 Hz).

``python -m benchmarks.lockstep_cycle [--cycles N] [--json PATH]`` starts ``tdcr sim --lockstep``
twice: as it runs by default (it serves the bus itself and its drives are the hub's in-process
client, :class:`firmware_bridge.remote_hub.HubBus`), and attached with ``--bus`` to a bus server
of its own process (``python -m firmware_bridge.transport``: every frame crosses two sockets).
On each it brings the drives up over the real transport and times N cycles of RPDOs + SYNC ->
all TPDOs (``drives``), then the same with a BX tracker request answered over the pty in every
cycle (``drives+tracker``, what a lockstep loop does).
"""

from __future__ import annotations

import statistics
import sys
import time
from typing import Any

from benchmarks.report import atomic_write_json, machine_info, parser, print_rows
from controller.rig_config import load_rig
from firmware_bridge.transport import start_remote_server
from simulator.sim_process import SimProcess, rig_on_sim

REPEATS = 3  # blocks of N cycles each; the median block is reported


def _blocks(drives: Any, client: Any, cycles: int, tracker: bool) -> float:
    """Median over REPEATS blocks of the wall time of one cycle, us."""
    per_cycle = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(cycles):
            drives.tick(None)
            if not drives.wait_for_tpdos(2.0):
                raise RuntimeError(f"no TPDOs from {drives.late_nodes()} within 2 s of a SYNC")
            if tracker:
                client.poll()
                client.request("BX")
                client.wait_reply()
        per_cycle.append((time.perf_counter() - t0) / cycles * 1e6)
    return statistics.median(per_cycle)


def _measure(sim_args: tuple[str, ...], cycles: int) -> dict[str, float]:
    rig = load_rig()
    with SimProcess("--lockstep", *sim_args) as sp, \
            rig_on_sim(sp, rig, shutdown=True) as (drives, client, _handle):
        return {"drives": _blocks(drives, client, cycles, False),
                "drives+tracker": _blocks(drives, client, cycles, True)}


def run(cycles: int) -> dict[str, Any]:
    """Both set-ups; keys ``in_process_hub`` and ``separate_server`` (us per cycle)."""
    result: dict[str, Any] = {"cycles": cycles, "repeats": REPEATS,
                              "in_process_hub": _measure((), cycles)}
    handle, url = start_remote_server()
    try:
        result["separate_server"] = _measure(("--bus", url), cycles)
    finally:
        handle.stop()
    result["machine"] = machine_info()
    return result


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=1000, help="cycles per timed block")
    args = p.parse_args(argv)
    res = run(args.cycles)
    rows = []
    for what in ("drives", "drives+tracker"):
        hub, sep = res["in_process_hub"][what], res["separate_server"][what]
        rows.append((f"{what}: us per lockstep cycle", f"{hub:.0f}",
                     f"separate server {sep:.0f}; real time 4000",
                     f"{sep / hub:.1f}x faster" if hub < sep else "no gain"))
    print_rows("lockstep cycle (tdcr sim --lockstep, cross-process bus, pty tracker)", rows)
    if args.json:
        atomic_write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``tdcr run`` with a bug planted in it, for the fault matrix (``benchmarks.faults``).

Two faults cannot be injected from outside the controller because they are the controller's
own: an exception raised in the cycle (a bug), and a model that turns non-finite mid-run.
This wrapper plants one, then runs the real ``tdcr run`` (same process, same transports)::

    python -m benchmarks.fault_hooks raise-in-cycle 2.0 -- --calibration C ... (tdcr run args)
    python -m benchmarks.fault_hooks nan-output 2.0 -- ...

``raise-in-cycle T``: the cycle raises ``RuntimeError`` at trajectory time T s.
``nan-output T``: the model's output is NaN from trajectory time T s on.
Never used by the shipped controller; the benchmark and its tests only.
"""

from __future__ import annotations

import argparse
import math
import sys

from controller.loop import control_loop
from controller.loop.control_loop import ControlLoop
from tdcr.run_args import main as run_main


def plant_raise_in_cycle(at_s: float) -> None:
    """``ControlLoop._command`` raises at trajectory time ``at_s`` (s)."""
    original = ControlLoop._command

    def command(self: ControlLoop, now: float) -> None:
        if self._traj_t_s >= at_s:
            raise RuntimeError(f"planted by benchmarks.fault_hooks at t = {self._traj_t_s:.3f} s")
        original(self, now)

    ControlLoop._command = command  # type: ignore[method-assign]


def plant_nan_output(at_s: float) -> None:
    """The model's lengths are NaN once the loop's trajectory time reaches ``at_s`` (s)."""
    original_init = ControlLoop.__init__

    def init(self: ControlLoop, *args, **kwargs) -> None:
        original_init(self, *args, **kwargs)
        call = self._infer
        nan = [math.nan] * 4

        def infer(x: float, y: float) -> list[float]:
            out = call(x, y)
            t = self._traj_t_s
            return nan if t == t and t >= at_s else out  # (t == t: not NaN before the start)

        self._infer = infer

    ControlLoop.__init__ = init  # type: ignore[method-assign]


PLANTS = {"raise-in-cycle": plant_raise_in_cycle, "nan-output": plant_nan_output}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit("usage: python -m benchmarks.fault_hooks FAULT AT_S -- TDCR_RUN_ARGS")
    cut = argv.index("--")
    p = argparse.ArgumentParser("python -m benchmarks.fault_hooks")
    p.add_argument("fault", choices=sorted(PLANTS))
    p.add_argument("at_s", type=float, help="trajectory time (s) the fault starts")
    args = p.parse_args(argv[:cut])
    PLANTS[args.fault](args.at_s)
    assert control_loop.ControlLoop is ControlLoop
    return run_main(argv[cut + 1:])


if __name__ == "__main__":
    raise SystemExit(main())

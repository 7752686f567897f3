"""How a ``tdcr run`` ends, as its caller sees it: the exit status of each way (:data:`EXIT_CODES`),
the ``stop`` record of ``summary.json``, and the summary of a run refused before it began."""

from __future__ import annotations

import time
from pathlib import Path

from controller.loop.safety import Stop, StopReason
from controller.records.atomic_io import atomic_write_json

__all__ = ["EXIT_BAD_INPUT", "EXIT_CODES", "EXIT_CRASH", "EXIT_OK", "EXIT_OPERATOR_STOP",
           "EXIT_SAFETY_STOP", "OPERATOR_STOPS", "exit_code", "stop_record", "write_refusal"]

OPERATOR_STOPS = (StopReason.SIGINT, StopReason.SIGTERM)
EXIT_OK, EXIT_CRASH, EXIT_BAD_INPUT, EXIT_SAFETY_STOP, EXIT_OPERATOR_STOP = 0, 1, 2, 3, 4
EXIT_CODES = {EXIT_OK: "run complete",
              EXIT_CRASH: "crash: an unexpected error, stopped safely (summary.json and the "
                          "traceback on stderr say where)",
              EXIT_BAD_INPUT: "bad input: rig file, arguments, bundle, calibration, weights, bus",
              EXIT_SAFETY_STOP: "safety stop (drive fault, lost link, tracker lost, model "
                                "output...): its reason on stderr and in summary.json",
              EXIT_OPERATOR_STOP: "stopped by a person: SIGINT (Ctrl-C) or SIGTERM (systemctl "
                                  "stop)"}


def exit_code(reason: StopReason) -> int:
    """The exit status of a run that stopped for ``reason`` (:data:`EXIT_CODES`)."""
    if reason is StopReason.RUN_COMPLETE:
        return EXIT_OK
    if reason in OPERATOR_STOPS:
        return EXIT_OPERATOR_STOP
    if reason is StopReason.CRASH:
        return EXIT_CRASH
    if reason is StopReason.BAD_INPUT:
        return EXIT_BAD_INPUT
    return EXIT_SAFETY_STOP


def stop_record(stop: Stop) -> dict[str, str]:
    """``summary.json``'s ``stop``: reason and action names, detail, and the text shown."""
    return {"reason": stop.reason.name, "action": stop.action.name, "detail": stop.detail,
            "text": str(stop)}


def write_refusal(out: Path | None, text: str) -> None:
    """``summary.json`` of a run refused before it began (a bad rig file or argument) in
    ``out``, when a folder was named: a record of what was refused and why."""
    if out is None:
        return
    atomic_write_json(out / "summary.json", {
        "stop": stop_record(Stop.of(StopReason.BAD_INPUT, text)), "phase": "set-up",
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "problems": [text]})

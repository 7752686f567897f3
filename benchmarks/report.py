"""Shared output of the benchmarks: a table on the terminal and a JSON file (written atomically)."""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from controller.records.atomic_io import atomic_write_json

__all__ = ["atomic_write_json", "machine_info", "parser", "per_call_us", "print_rows",
           "write_json"]


def parser(description: str) -> argparse.ArgumentParser:
    """An argument parser with the ``--json PATH`` option every benchmark takes."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--json", metavar="PATH", help="also write the measured figures as JSON")
    return p


def write_json(path: str | os.PathLike[str] | None, data: Any) -> None:
    """The ``--json PATH`` output: ``data`` written atomically (folders made), and said; nothing
    when ``path`` is None or empty."""
    if not path:
        return
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, data)
    print(f"wrote {path}")


def machine_info() -> dict[str, Any]:
    """Where and when the figures were measured."""
    return {"host": platform.node(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def print_rows(title: str, rows: list[tuple[str, str, str, str]]) -> None:
    """Print (figure, measured, reference, verdict) rows as a table."""
    table = Table(title=title)
    for col in ("figure", "measured", "reference / goal", "ok"):
        table.add_column(col)
    for row in rows:
        table.add_row(*row)
    Console().print(table)


def per_call_us(fn: Callable[[], object], calls: int) -> np.ndarray:
    """Wall time of each of ``calls`` calls, in microseconds."""
    out = np.empty(calls)
    clock = time.perf_counter
    for i in range(calls):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out * 1e6

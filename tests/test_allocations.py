"""The allocation-free-tick tests (names with "allocat", tracemalloc) in a process of their own
when the suite runs under pytest-xdist: tracemalloc counts every thread of a process, and an
xdist worker's threads allocated into their measurements (peaks of 100-600 bytes, now and
then). Run in one process (plain ``pytest``) they run in place and this test skips."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ALLOCATION_RUN, ALLOCATION_TESTS

ROOT = Path(__file__).resolve().parents[1]


def test_the_tick_memory_tests_pass_in_a_process_of_their_own() -> None:
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        pytest.skip("one process: the allocation tests ran in place")
    files = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "tests").glob("test_*.py")
                   if re.search(rf"^def test_\w*{ALLOCATION_TESTS}", p.read_text(), re.M))
    assert len(files) >= 10, files
    env = {**os.environ, ALLOCATION_RUN: "1"}
    env.pop("PYTEST_XDIST_WORKER", None)
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
           "-k", ALLOCATION_TESTS, *files]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    tail = "\n".join((proc.stdout + proc.stderr).splitlines()[-30:])
    assert proc.returncode == 0, tail
    m = re.search(r"(\d+) passed", proc.stdout)
    assert m and int(m.group(1)) >= 11, tail
    assert not re.search(r"\d+ (failed|error)", proc.stdout), tail

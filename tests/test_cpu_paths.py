"""The tests that assert learned or optimised figures (marker ``learned``) pass on another CPU's
code paths too: they run again in a subprocess with the math libraries' CPU dispatch switched
to their generic paths (docs/models.md, "Reproducibility across CPUs").

Each switch moved figures of the learned tests on this machine kind (AMD EPYC, AVX-512):

- ``MKL_CBWR=COMPATIBLE``: torch's MKL in its reproducible mode (the online replica's RMVDPE);
- ``ATEN_CPU_CAPABILITY=default``: torch's own kernels without AVX2/AVX-512 (the replica, the
  offline training's losses);
- ``NUMBA_CPU_NAME=generic`` is not set: it moved the L-BFGS refinement's loss (0.00181 ->
  0.00201) only while the learner's kernels used fast-math; without it the native and generic
  kernels agree to the bit (0.00258 both), and a clean checkout would compile every kernel a
  second time (20-50 s) for nothing;
- ``OPENBLAS_CORETYPE=Prescott``: numpy's and scipy's OpenBLAS (which the kernels' matrix
  products call) on its SSE3 kernels (the same loss: 0.00181 -> 0.00139).

"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: the generic code paths: CPU dispatch switches of MKL, ATen and OpenBLAS
GENERIC_CPU_ENV = {
    "MKL_CBWR": "COMPATIBLE",
    "ATEN_CPU_CAPABILITY": "default",
    "OPENBLAS_CORETYPE": "Prescott",
    # one thread each, as on a one-core machine: no spinning worker threads beside the suite;
    # OpenBLAS's thread count moved the released-tendon replica's figures (encoder targets)
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
}
#: set in the subprocess: this test does not run itself again
NESTED = "TDCR_CPU_PATHS_RUN"


def learned_test_files() -> list[str]:
    """The test files that mark tests ``learned`` (collecting only these keeps the subprocess
    from importing the whole suite)."""
    here = Path(__file__).name
    return sorted(str(p.relative_to(ROOT)) for p in (ROOT / "tests").glob("test_*.py")
                  if p.name != here and "pytest.mark.learned" in p.read_text())


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_learned_figures_hold_on_the_generic_cpu_paths() -> None:
    if os.environ.get(NESTED):  # pragma: no cover - only if someone selects it in the rerun
        return
    files = learned_test_files()
    assert "tests/test_online_replica.py" in files and "tests/test_ccminn_fit.py" in files
    env = {**os.environ, **GENERIC_CPU_ENV, NESTED: "1"}
    cmd = [sys.executable, "-m", "pytest", "-m", "learned", "-q", "-p", "no:cacheprovider",
           *files]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    tail = "\n".join((proc.stdout + proc.stderr).splitlines()[-40:])
    assert proc.returncode == 0, tail
    summary = re.search(r"(\d+) passed", proc.stdout)
    assert summary and int(summary.group(1)) > 0, tail
    assert not re.search(r"\d+ (failed|error)", proc.stdout), tail

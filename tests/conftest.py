"""Shared pytest fixtures."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def rig():
    """The shipped example rig."""
    from controller.rig_config import load_rig

    return load_rig()


#: The slowest modules first (measured with --durations), so that pytest-xdist's workers start
#: on the long work and end together: every module with a test over ~4 s is here, so that the
#: last tests handed out are short ones (a worker holds up to 3 tests ahead: a long one among
#: the last leaves the other worker idle at the end). run_bundle first: it makes the suite's
#: one calibration (sim_bundle) that test_run waits for, while the other worker runs the
#: real-time tests. (The xdist_group modules go out before all others anyway, largest first.)
LONG_FIRST = ("test_run_bundle.py", "test_realtime_e2e.py", "test_cpu_paths.py",
              "test_experiments.py", "test_run.py", "test_run_exits.py", "test_calibrate.py",
              "test_experiment_controller_host.py", "test_calibration_sim.py",
              "test_allocations.py", "test_faults_benchmark.py", "test_closed_loop.py",
              "test_deploy.py", "test_fkm.py", "test_master_heartbeat.py",
              "test_loop_benchmark.py", "test_learner_start.py", "test_learner.py",
              "test_plain_adam.py", "test_doctor.py", "test_online_replica.py",
              "test_igtl_run.py", "test_reference_marker.py", "test_open_path_run.py",
              "test_ndi_reference.py", "test_doctor_vega.py", "test_ndi_tcp.py")


#: the pytest-xdist group of every test marked ``realtime``: they run one after another on one
#: worker. Their processes run SCHED_FIFO (a real-time ``tdcr sim`` at 40, ``tdcr run``'s loop at
#: 50, a computation beside the ticks at 20); two such tests at once on 2 CPUs starved each
#: other's drive heartbeats and TPDOs (CI and clean clones: 1-2 such failures in 4 runs).
REALTIME_GROUP = "realtime"

#: the allocation-free-tick tests (tracemalloc): their names say "allocat"
ALLOCATION_TESTS = "allocat"
#: set in tests/test_allocations.py's process of its own
ALLOCATION_RUN = "TDCR_ALLOCATION_RUN"


def pytest_collection_modifyitems(session, config, items) -> None:
    """Put the LONG_FIRST modules' tests first (in that order), the rest as collected. In a
    pytest-xdist worker the allocation tests are left to tests/test_allocations.py: tracemalloc
    counts every thread, and the worker's own threads allocated into their measurements. The
    ``realtime`` tests go into one xdist group (:data:`REALTIME_GROUP`)."""
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FIRST)))  # stable
    for item in items:
        if item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.xdist_group(REALTIME_GROUP))
    if os.environ.get("PYTEST_XDIST_WORKER") and not os.environ.get(ALLOCATION_RUN):
        skip = pytest.mark.skip(reason="an allocation measurement: tests/test_allocations.py "
                                       "runs it in a process without pytest-xdist's threads")
        for item in items:
            if ALLOCATION_TESTS in item.name:
                item.add_marker(skip)


def _shared_dir(tmp_path_factory) -> Path:
    """A folder every pytest-xdist worker of this run sees (this run's own base folder when
    the suite runs in one process)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def _shared_lab(tmp_path_factory, name: str, rig_text: str) -> dict:
    """A lab folder after ``tdcr calibrate --rig RIG --skip-collection --train pretrain`` on
    the emulated rig with the rig file ``rig_text``: ``{"cwd", "rig_path", "root"}``; ``root``
    is ``cwd/calibrations`` (bundles/ and current).

    One calibration per test run and ``name``: the first worker to need it makes it (the
    others wait on a file lock), and each worker gets its own copy of the lab folder."""
    import shutil

    from _sim import calibrate_on_sim
    from filelock import FileLock

    shared = _shared_dir(tmp_path_factory)
    made = shared / f"{name}-lab"
    with FileLock(str(shared / f"{name}.lock")):
        if not (made / ".complete").exists():
            shutil.rmtree(made, ignore_errors=True)
            made.mkdir()
            rig_path = made / "my_rig.toml"
            rig_path.write_text(rig_text)
            proc = calibrate_on_sim(made, rig_path, "--skip-collection", "--train", "pretrain")
            assert proc.returncode == 0, proc.stderr[-3000:]
            (made / ".complete").write_text("ok\n")
    cwd = tmp_path_factory.mktemp("lab")
    shutil.copytree(made, cwd, symlinks=True, dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns(".complete"))
    return {"cwd": cwd, "rig_path": cwd / "my_rig.toml", "root": cwd / "calibrations"}


@pytest.fixture(scope="session")
def sim_bundle(tmp_path_factory) -> dict:
    """A lab folder after docs/deploy.md's ``tdcr calibrate --rig "$RIG"`` on the emulated rig
    with the shipped rig file (see ``_shared_lab``): zeroing, registration and the
    CC-pretrained weights; the data collection is skipped."""
    from controller.rig_config import default_rig_path

    return _shared_lab(tmp_path_factory, "sim-bundle", default_rig_path().read_text())


def reference_rig_text() -> str:
    """The shipped rig with the placeholder reference tool, and the filter told the relative
    pose's noise: ~0.37 mm per axis on the simulated tracker (the reference's rotation noise
    over the ~270 mm to the tip), against 0.12-0.25 mm of the tip alone (docs/controller.md)."""
    from controller.rig_config import default_rig_path

    text = default_rig_path().read_text()
    assert text.count('reference_rom = ""') == 1
    assert text.count("measurement_noise_mm = 0.25") == 1
    return text.replace('reference_rom = ""', 'reference_rom = "placeholder"').replace(
        "measurement_noise_mm = 0.25", "measurement_noise_mm = 0.4")


@pytest.fixture(scope="session")
def fast_rig(tmp_path_factory) -> Path:
    """The shipped rig file at the lockstep tests' control rate (``_sim.lockstep_rig``)."""
    from _sim import lockstep_rig

    return lockstep_rig(tmp_path_factory.mktemp("fast-rig") / "rig.toml")


@pytest.fixture(scope="session")
def ref_bundle(tmp_path_factory) -> dict:
    """Like ``sim_bundle``, calibrated with the reference tool: the registration maps the
    reference tool's frame to the base."""
    return _shared_lab(tmp_path_factory, "ref-bundle", reference_rig_text())

"""How the learner process is started: forked while the controller has one thread, else
spawned; either way it trains and publishes."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from benchmarks.learner import ALPHA, distorted_cc_pool, pretrained_weights
from controller.learning.ftrl import FtrlParams
from controller.learning.learner import PROCESS_NAME, LearnerHandle, LearnerOptions
from controller.learning.online_training import TrainerSpec


@pytest.fixture(scope="module")
def spec_and_weights(rig):
    spec = TrainerSpec.from_rig(rig, ftrl=FtrlParams.from_config(rig.learning, alpha=ALPHA))
    return spec, pretrained_weights(rig)


def _one_update_published(handle: LearnerHandle) -> None:
    handle.submit(*distorted_cc_pool(100))
    end = time.monotonic() + 60.0
    while handle.stats()["updates"] < 1:
        assert handle.is_alive(), f"learner died: exit code {handle.last_exitcode}"
        assert time.monotonic() < end, "no update from the learner"
        time.sleep(0.01)
    assert handle.stats()["published"] == 1, handle.stats()
    pid = handle.pid
    comm = Path(f"/proc/{pid}/comm")
    if comm.exists():  # ps / top / pgrep name the learner, forked or spawned
        assert comm.read_text().strip() == PROCESS_NAME


def test_single_threaded_start_forks_and_the_child_learns(spec_and_weights):
    if threading.active_count() != 1:
        pytest.skip("another thread runs in this test process: the learner is spawned")
    spec, w0 = spec_and_weights
    with LearnerHandle(spec, w0, LearnerOptions(pool_capacity=100)) as handle:
        handle.start()
        assert handle.start_method == "fork"
        _one_update_published(handle)


def test_start_beside_another_thread_spawns(spec_and_weights):
    spec, w0 = spec_and_weights
    release = threading.Event()
    other = threading.Thread(target=release.wait, args=(60.0,))
    other.start()
    try:
        with LearnerHandle(spec, w0, LearnerOptions(pool_capacity=100)) as handle:
            handle.start()
            assert handle.start_method == "spawn"
            _one_update_published(handle)
    finally:
        release.set()
        other.join()

"""Seqlocked shared-memory vectors: round trip, rejections, and a cross-process torture test."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np
import pytest

from controller.learning.weight_share import (
    HEADER_BYTES,
    SharedVector,
    adoption_cost_us,
    publish_counting,
)


@pytest.fixture
def sv():
    seg = SharedVector.create(16)
    yield seg
    seg.close()


def test_round_trip_and_nothing_new(sv: SharedVector) -> None:
    w, r = sv.writer(), sv.reader(exact_length=16)
    into = np.zeros(16, dtype=np.float32)
    assert r.try_read(into) is None and sv.version == 0  # nothing published yet
    vec = np.arange(16, dtype=np.float32)
    assert w.publish(vec) == 1
    assert r.pending()
    assert r.try_read(into) == 1
    np.testing.assert_array_equal(into, vec)
    assert r.try_read(into) is None and not r.pending()
    assert w.publish(vec * 2) == 2 and r.try_read(into) == 2
    np.testing.assert_array_equal(into, vec * 2)
    assert r.accepted == 2 and r.rejected == 0


def test_other_process_handle_sees_the_same_segment(sv: SharedVector) -> None:
    other = SharedVector.attach(sv.name)
    try:
        other.writer().publish(np.full(16, 5.0, dtype=np.float32))
        into = np.zeros(16, dtype=np.float32)
        assert sv.reader().try_read(into) == 1 and np.all(into == 5.0)
    finally:
        other.close()


def test_bad_checksum_is_refused_and_destination_untouched(sv: SharedVector) -> None:
    w, r = sv.writer(), sv.reader()
    w.publish(np.ones(16, dtype=np.float32))
    payload = np.ndarray((16,), dtype="<f4", buffer=sv._shm.buf, offset=HEADER_BYTES)
    payload[3] = 7.0  # corruption behind the seqlock's back
    into = np.full(16, -1.0, dtype=np.float32)
    assert r.try_read(into) is None
    assert r.bad_checksum == 1 and np.all(into == -1.0)
    assert r.try_read(into) is None and r.bad_checksum == 1  # a refused version stays refused
    del payload


def test_writer_that_died_mid_copy(sv: SharedVector) -> None:
    w, r = sv.writer(), sv.reader()
    w.publish(np.ones(16, dtype=np.float32))
    hdr = np.ndarray((8,), dtype="<u8", buffer=sv._shm.buf)
    hdr[0] += 1  # odd: a writer entered its window and never left
    into = np.zeros(16, dtype=np.float32)
    assert r.try_read(into) is None and r.busy == 1 and np.all(into == 0.0)
    restarted = sv.writer()
    assert restarted.next_version == 3  # the aborted publication used up version 2
    v = restarted.publish(np.full(16, 3.0, dtype=np.float32))
    assert v == 3 and r.try_read(into) == 3 and np.all(into == 3.0)
    del hdr


def test_length_checks(sv: SharedVector) -> None:
    w = sv.writer()
    w.publish(np.ones(10, dtype=np.float32))
    exact = sv.reader(exact_length=16)
    assert exact.try_read(np.zeros(16, dtype=np.float32)) is None and exact.bad_length == 1
    short = sv.reader()
    assert short.try_read(np.zeros(8, dtype=np.float32)) is None and short.bad_length == 1
    var = sv.reader()
    into = np.zeros(16, dtype=np.float32)
    assert var.try_read(into) == 1 and var.length == 10 and into[:10].sum() == 10
    with pytest.raises(ValueError, match="exceeds the shared capacity 16"):
        w.publish(np.ones(17, dtype=np.float32))
    with pytest.raises(ValueError, match="float32"):
        w.publish(np.ones(4))
    with pytest.raises(ValueError, match="into must be a 1-D float32"):
        var.try_read(np.zeros(16))


def test_attach_missing_and_foreign_segments() -> None:
    with pytest.raises(FileNotFoundError, match="no shared vector named 'tdcr_nope_'"):
        SharedVector.attach("tdcr_nope_")
    from multiprocessing import shared_memory

    raw = shared_memory.SharedMemory(create=True, size=128)
    try:
        with pytest.raises(ValueError, match="not a tdcr shared vector"):
            SharedVector.attach(raw.name)
    finally:
        raw.close()
        raw.unlink()
    with pytest.raises(ValueError, match="capacity"):
        SharedVector.create(0)


def test_torture_no_torn_vector_is_ever_accepted() -> None:
    """A writer process publishes continuously vectors whose every value equals their version;
    every vector the reader accepts must be exactly one that was published."""
    n = 50_000  # 200 kB: long copies, so the reader often overlaps the writer
    seg = SharedVector.create(n)
    proc = mp.get_context("spawn").Process(target=publish_counting, args=(seg.name, 2.0, n),
                                           daemon=True)
    try:
        r = seg.reader(exact_length=n)
        into = np.zeros(n, dtype=np.float32)
        proc.start()
        deadline = time.monotonic() + 30.0
        while seg.version == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert seg.version > 0, "the writer process never published"
        versions = []
        while proc.is_alive() and len(versions) < 400:
            v = r.try_read(into)
            if v is not None:
                assert into[0] == v and np.all(into == into[0]), f"torn vector accepted at {v}"
                versions.append(v)
        assert len(versions) >= 20
        assert versions == sorted(set(versions))  # versions only move forward
        assert r.busy + r.torn > 0  # the race was exercised, and refused
        assert r.bad_checksum == 0  # the seqlock alone caught every overlap
    finally:
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
        seg.close()


def test_adoption_cost_function_reports_its_figures() -> None:
    out = adoption_cost_us(n_params=720, reads=200)
    for key in ("adopt_us_median", "adopt_us_p99", "publish_us_median", "crc32_us_median"):
        assert np.isfinite(out[key]) and out[key] > 0

"""A float32 vector published from one process to others through shared memory (seqlock).

Used twice: the learner publishes weight vectors to the control loop, and the loop hands its
data cache pool to the learner. One writer, any number of readers; neither side ever blocks or
takes a lock, and nothing is pickled.

Segment layout (``multiprocessing.shared_memory``; little-endian uint64 header of 64 bytes, then
``capacity`` float32 values)::

    [0] seq       seqlock counter: odd while the writer is copying, even when done
    [1] magic     MAGIC, written once at creation
    [2] capacity  payload capacity (float32 values)
    [3] length    values in the current payload        (written inside the odd window)
    [4] checksum  zlib.crc32 of the payload's bytes    (written inside the odd window)

The published *version* is ``seq // 2``: 1 for the first publication, monotonic for the life of
the segment, also across writer restarts (a writer that died inside the odd window leaves an odd
``seq``; the next writer continues from it).

A reader copies the payload into a private staging buffer, then re-reads ``seq``: a change means
the writer was copying meanwhile (a torn read, rejected and counted). Only then is the checksum
compared and the staging buffer copied into the caller's array, so the caller's array (the live
model's flat buffer) never sees a torn vector. Ordering: each header access and the payload copy
are separate numpy calls, so neither Python nor the C compiler reorders them; x86-64 keeps
stores in order and loads in order (TSO). On a weakly ordered CPU the checksum is what catches a
read that slipped through.
"""

from __future__ import annotations

import multiprocessing as mp
import time
import zlib
from multiprocessing import shared_memory

import numpy as np

__all__ = [
    "HEADER_BYTES",
    "MAGIC",
    "SharedVector",
    "SharedVectorReader",
    "SharedVectorWriter",
    "adoption_cost_us",
    "checksum",
    "publish_counting",
]

HEADER_BYTES = 64
MAGIC = 0x7464_6372_7376_3031  # "tdcrsv01"
_SEQ, _MAGIC, _CAP, _LEN, _CRC = range(5)


def checksum(vec: np.ndarray) -> int:
    """zlib.crc32 of a contiguous float32 vector's bytes (about 2.4 us for 720 values here)."""
    return zlib.crc32(vec)


class SharedVector:
    """One shared-memory segment holding a seqlocked float32 vector of up to ``capacity`` values.

    ``SharedVector.create(capacity)`` makes a new segment (this object owns it: ``close()``
    unlinks it); ``SharedVector.attach(name)`` opens an existing one. ``writer()`` and
    ``reader()`` give the two ends.
    """

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self._shm = shm
        self.owner = owner
        self.name: str = shm.name
        self._hdr = np.ndarray((8,), dtype="<u8", buffer=shm.buf, offset=0)
        if int(self._hdr[_MAGIC]) != MAGIC:
            raise ValueError(f"shared memory {shm.name!r} is not a tdcr shared vector "
                             f"(magic {int(self._hdr[_MAGIC]):#x})")
        self.capacity = int(self._hdr[_CAP])
        if shm.size < HEADER_BYTES + 4 * self.capacity:
            raise ValueError(f"shared memory {shm.name!r} is {shm.size} bytes, too small for "
                             f"its capacity {self.capacity}")
        self._payload = np.ndarray((self.capacity,), dtype="<f4", buffer=shm.buf,
                                   offset=HEADER_BYTES)

    @classmethod
    def create(cls, capacity: int) -> SharedVector:
        """A new zeroed segment for up to ``capacity`` float32 values (version 0: nothing yet)."""
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be a whole number >= 1, got {capacity!r}")
        shm = shared_memory.SharedMemory(create=True, size=HEADER_BYTES + 4 * capacity)
        hdr = np.ndarray((8,), dtype="<u8", buffer=shm.buf, offset=0)
        hdr[:] = 0
        hdr[_CAP] = capacity
        hdr[_MAGIC] = MAGIC
        del hdr
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> SharedVector:
        """Open an existing segment by name (FileNotFoundError naming it if it does not exist)."""
        try:
            shm = shared_memory.SharedMemory(name=name)
        except FileNotFoundError:
            raise FileNotFoundError(f"no shared vector named {name!r}") from None
        return cls(shm, owner=False)

    @property
    def version(self) -> int:
        """Version of the last completed publication (0: none)."""
        return int(self._hdr[_SEQ]) // 2

    def writer(self) -> SharedVectorWriter:
        """The writing end; there must be one writer at a time."""
        return SharedVectorWriter(self)

    def reader(self, exact_length: int | None = None) -> SharedVectorReader:
        """A reading end; ``exact_length``: reject payloads of another length (counted)."""
        return SharedVectorReader(self, exact_length)

    def close(self) -> None:
        """Unmap the segment; the owner also unlinks it. Idempotent."""
        if self._shm is None:
            return
        self._hdr = None  # type: ignore[assignment]
        self._payload = None  # type: ignore[assignment]
        shm, self._shm = self._shm, None
        try:
            shm.close()
        except BufferError:  # pragma: no cover - a view still exported; unmapped at exit
            pass
        if self.owner:
            try:
                shm.unlink()
            except FileNotFoundError:  # pragma: no cover - already gone
                pass

    def __enter__(self) -> SharedVector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SharedVectorWriter:
    """Publishes vectors into a :class:`SharedVector` (single writer)."""

    def __init__(self, sv: SharedVector) -> None:
        self._sv = sv
        self._hdr = sv._hdr
        self._payload = sv._payload
        self.capacity = sv.capacity
        self.published = 0

    @property
    def next_version(self) -> int:
        """The version the next :meth:`publish` will return."""
        s = int(self._hdr[_SEQ])
        return (s + (s & 1) + 2) // 2

    def publish(self, vec: np.ndarray) -> int:
        """Publish a 1-D float32 vector of at most ``capacity`` values; returns its version."""
        if not (isinstance(vec, np.ndarray) and vec.ndim == 1 and vec.dtype == np.float32):
            raise ValueError("publish needs a 1-D float32 numpy array, got "
                             f"{type(vec).__name__} {getattr(vec, 'dtype', '')} "
                             f"{getattr(vec, 'shape', '')}")
        n = vec.shape[0]
        if n > self.capacity:
            raise ValueError(f"vector of {n} values exceeds the shared capacity {self.capacity}")
        vec = np.ascontiguousarray(vec)
        crc = checksum(vec)  # before the odd window, to keep it short
        hdr = self._hdr
        s = int(hdr[_SEQ])
        s += s & 1  # a writer that died mid-copy left seq odd
        hdr[_SEQ] = s + 1
        np.copyto(self._payload[:n], vec)
        hdr[_LEN] = n
        hdr[_CRC] = crc
        hdr[_SEQ] = s + 2
        self.published += 1
        return (s + 2) // 2


class SharedVectorReader:
    """Non-blocking reads of a :class:`SharedVector`; counts what it rejected.

    Counters: ``busy`` (writer inside its odd window), ``torn`` (seq changed during the copy),
    ``bad_checksum``, ``bad_length`` (length over the destination's, or not ``exact_length``),
    ``accepted``.
    """

    def __init__(self, sv: SharedVector, exact_length: int | None = None) -> None:
        self._sv = sv
        self._hdr = sv._hdr
        self._payload = sv._payload
        self._stage = np.empty(sv.capacity, dtype=np.float32)
        self.exact_length = exact_length
        self.last_seq = 0
        self.length = 0
        self.busy = 0
        self.torn = 0
        self.bad_checksum = 0
        self.bad_length = 0
        self.accepted = 0

    @property
    def rejected(self) -> int:
        """Reads refused for a torn copy, a bad checksum or a bad length."""
        return self.torn + self.bad_checksum + self.bad_length

    def pending(self) -> bool:
        """True if a publication newer than the last one read (or refused) exists."""
        return int(self._hdr[_SEQ]) != self.last_seq

    def try_read(self, into: np.ndarray) -> int | None:
        """Copy a new, intact payload into ``into[:length]`` and return its version.

        None when nothing new was published, the writer is mid-copy, the copy was torn or the
        checksum or length is wrong; ``into`` is then untouched. Never blocks. ``into`` must be a
        1-D float32 array (ValueError otherwise); ``self.length`` is the payload's length.
        """
        if into.dtype != np.float32 or into.ndim != 1:
            raise ValueError(f"into must be a 1-D float32 array, got {into.dtype} {into.shape}")
        hdr = self._hdr
        s1 = int(hdr[_SEQ])
        if s1 == self.last_seq:
            return None
        if s1 & 1:
            self.busy += 1
            return None
        n = int(hdr[_LEN])
        crc = int(hdr[_CRC])
        n_copy = min(n, self._stage.shape[0])
        stage = self._stage[:n_copy]
        np.copyto(stage, self._payload[:n_copy])
        if int(hdr[_SEQ]) != s1:
            self.torn += 1
            return None
        self.last_seq = s1  # settled: never look at this publication again
        if n > into.shape[0] or (self.exact_length is not None and n != self.exact_length):
            self.bad_length += 1
            return None
        if checksum(stage) != crc:
            self.bad_checksum += 1
            return None
        np.copyto(into[:n], stage)
        self.length = n
        self.accepted += 1
        return s1 // 2


# ------------------------------------------------------------------ self-check and measurement

def publish_counting(name: str, duration_s: float, length: int) -> int:
    """Publish to segment ``name`` for ``duration_s``: each vector has every value equal to its
    version (exact in float32 below 2**24). Returns the number published. The writer of the
    torture test and of :func:`adoption_cost_us`'s contended case; run it in another process."""
    sv = SharedVector.attach(name)
    try:
        w = sv.writer()
        vec = np.empty(length, dtype=np.float32)
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            vec.fill(float(w.next_version))
            w.publish(vec)
        return w.published
    finally:
        sv.close()


def adoption_cost_us(n_params: int = 720, reads: int = 20000, contended: bool = False
                     ) -> dict[str, float]:
    """Median and p99 (us) of one successful ``try_read`` into a model-sized buffer (copy into
    staging, re-check, crc32, copy into the destination), plus ``publish_us_median``.

    ``contended=True`` runs :func:`publish_counting` in a spawned process meanwhile and also
    reports the share of reads refused as busy or torn.
    """
    sv = SharedVector.create(n_params)
    try:
        w = sv.writer()
        r = sv.reader(exact_length=n_params)
        dest = np.zeros(n_params, dtype=np.float32)
        src = np.arange(n_params, dtype=np.float32)
        clock = time.perf_counter_ns
        t_pub = np.empty(reads)
        t_read = np.empty(reads)
        for i in range(reads):
            t0 = clock()
            w.publish(src)
            t1 = clock()
            r.try_read(dest)
            t2 = clock()
            t_pub[i] = t1 - t0
            t_read[i] = t2 - t1
        out = {"adopt_us_median": float(np.median(t_read)) / 1e3,
               "adopt_us_p99": float(np.percentile(t_read, 99)) / 1e3,
               "publish_us_median": float(np.median(t_pub)) / 1e3,
               "crc32_us_median": _crc_us(src)}
        if contended:
            out.update(_contended(sv, n_params))
        return out
    finally:
        sv.close()


def _crc_us(vec: np.ndarray, calls: int = 20000) -> float:
    t = np.empty(calls)
    clock = time.perf_counter_ns
    for i in range(calls):
        t0 = clock()
        checksum(vec)
        t[i] = clock() - t0
    return float(np.median(t)) / 1e3


def _contended(sv: SharedVector, n: int, duration_s: float = 1.0) -> dict[str, float]:
    ctx = mp.get_context("spawn")
    proc = ctx.Process(target=publish_counting, args=(sv.name, duration_s, n), daemon=True)
    r = sv.reader(exact_length=n)
    dest = np.zeros(n, dtype=np.float32)
    proc.start()
    attempts = 0
    try:
        while sv.version == 0 and proc.is_alive():
            time.sleep(0.001)
        while proc.is_alive():
            attempts += 1
            r.try_read(dest)
    finally:
        proc.join(5.0)
        if proc.is_alive():  # pragma: no cover
            proc.kill()
            proc.join()
    tries = max(attempts, 1)
    return {"contended_accepted": float(r.accepted), "contended_busy_share": r.busy / tries,
            "contended_torn_share": r.torn / tries}

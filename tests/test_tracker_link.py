"""The loop's tracker link: a failed line closed, re-opened off the caller's thread, handed
over once (controller/loop/tracker_link.py)."""

from __future__ import annotations

import threading
import time

import pytest

from controller.loop.tracker_link import TrackerLink


class Client:
    def __init__(self, name: str) -> None:
        self.name = name
        self.closed = False

    def close(self) -> None:
        self.closed = True


def _take(link: TrackerLink, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        new = link.take()
        if new is not None:
            return new
        time.sleep(0.01)
    raise AssertionError("never re-opened")


def test_a_lost_line_is_closed_and_reopened_in_the_background():
    tries = []
    caller = threading.get_ident()

    def connect():
        tries.append(threading.get_ident())
        if len(tries) < 3:
            raise OSError("could not open port /dev/ttyUSB0: No such file or directory")
        return Client("new"), 7

    link = TrackerLink(connect, retry_s=0.01)
    old = Client("old")
    link.lost(old, OSError("write failed: [Errno 5] Input/output error"))
    assert old.closed and link.losses == 1 and "Input/output error" in link.last_error
    client, handle = _take(link)
    assert client.name == "new" and handle == 7
    assert link.take() is None  # handed over once
    assert link.reconnects == 1 and len(tries) == 3
    assert caller not in tries  # never on the cycle's thread
    link.close()


def test_without_a_connect_the_line_stays_down_and_close_releases_an_untaken_client():
    link = TrackerLink(None)
    link.lost(Client("old"), OSError("gone"))
    assert not link.reconnecting and link.take() is None
    made = Client("made")
    link2 = TrackerLink(lambda: (made, 1), retry_s=0.01)
    link2.lost(Client("old"), OSError("gone"))
    deadline = time.monotonic() + 10.0
    while link2.reconnects == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    link2.close()  # never taken: closed with the link
    assert made.closed


def test_retry_must_be_positive():
    with pytest.raises(ValueError, match="retry_s"):
        TrackerLink(None, retry_s=0.0)

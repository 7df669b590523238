"""A one-slot mailbox between a receiving thread and a processing thread: the newest wins.

When scans arrive faster than they are processed, a queue makes every scan wait behind the
older ones and the latency grows without bound; this slot holds only the newest item, so a
scan waits at most for the one being processed. Every item that is replaced before it was
taken is counted in `overwritten` (the node reports them as `stale` drops).

Thread-safe: `put` from one thread (the ROS subscription callback), `take` from another
(the processing loop); `close` wakes a waiting `take`, which then returns None.
"""
from __future__ import annotations

import threading
import time
from typing import Generic, TypeVar

Item = TypeVar("Item")


class LatestMailbox(Generic[Item]):
    """Holds at most one item: the newest `put` (module docstring)."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._item: Item | None = None
        self._put_time: float | None = None
        self._closed = False
        self.received = 0
        self.overwritten = 0

    def put(self, item: Item) -> bool:
        """Store `item`, replacing (and counting) one not yet taken; False after close."""
        with self._condition:
            if self._closed:
                return False
            self.received += 1
            if self._item is not None:
                self.overwritten += 1
            self._item, self._put_time = item, time.perf_counter()
            self._condition.notify()
            return True

    def take(self, timeout: float | None = None) -> tuple[Item, float] | None:
        """(the newest item, seconds it waited in the slot), waiting up to `timeout` seconds
        (None: until an item or close); None on timeout or once closed."""
        with self._condition:
            if not self._condition.wait_for(lambda: self._item is not None or self._closed, timeout):
                return None
            if self._item is None:
                return None
            item, waited = self._item, time.perf_counter() - self._put_time
            self._item = self._put_time = None
            return item, waited

    @property
    def closed(self) -> bool:
        """True once close() was called."""
        return self._closed

    def close(self) -> None:
        """Refuse further items and wake the taker; an item still in the slot is discarded."""
        with self._condition:
            self._closed = True
            self._item = None
            self._condition.notify_all()

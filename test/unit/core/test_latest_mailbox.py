"""LatestMailbox: the newest item wins, stale ones are counted, close wakes the taker."""
from __future__ import annotations

import threading
import time

from dbicp_ros.latest_mailbox import LatestMailbox


def test_the_newest_item_wins_and_the_replaced_ones_are_counted():
    box = LatestMailbox()
    for k in range(5):
        assert box.put(k)
    item, waited = box.take(timeout=0.1)
    assert item == 4 and waited >= 0.0
    assert (box.received, box.overwritten) == (5, 4)
    assert box.take(timeout=0.01) is None  # empty again


def test_a_fast_producer_and_a_slow_consumer_keep_the_wait_bounded():
    """20 Hz in, 10 Hz processing: about half the items are stale, and none waits for more
    than the item being processed (a queue would make the last ones wait about 2 s; the
    bound leaves ample slack for a loaded machine)."""
    box = LatestMailbox()
    taken, waits = [], []

    def consumer():
        while (got := box.take()) is not None:
            taken.append(got[0])
            waits.append(got[1])
            time.sleep(0.1)  # processing

    worker = threading.Thread(target=consumer)
    worker.start()
    for k in range(40):
        box.put(k)
        time.sleep(0.05)
    time.sleep(0.15)
    box.close()
    worker.join(timeout=2.0)
    assert not worker.is_alive()
    assert taken == sorted(taken) and taken[-1] >= 38
    assert len(taken) + box.overwritten == 40
    assert 5 <= box.overwritten <= 35
    assert max(waits) < 1.0


def test_close_wakes_a_waiting_taker_and_refuses_items():
    box = LatestMailbox()
    result = []
    worker = threading.Thread(target=lambda: result.append(box.take()))
    worker.start()
    time.sleep(0.05)
    box.close()
    worker.join(timeout=2.0)
    assert result == [None] and not box.put(1)

"""What the live view's Zenoh callbacks hand to its sender thread, without ever waiting on it.

A callback runs on Zenoh's own threads: if it encoded a JPEG, or waited for a slow viewer, the session would fall
behind for every key. So a callback only files the sample and returns:

* a key whose messages carry images (camera, labels, the plan's seg/BEV) keeps its **latest** sample only, at
  most ``max_hz`` a second: a frame that arrives before its turn is skipped (``rate_skipped``), and
  a kept frame that the sender has not taken before the next one arrives is replaced (``superseded``: the encoder
  or the viewer's link is slower than ``max_hz``);
* any other key's samples queue in order (plots want every point), up to ``queue_max``; beyond it the oldest is
  dropped (``queue_dropped``).

The sender takes everything filed so far in one call (queued samples first, so a route arrives before the plan
drawn with it).
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Any, Callable

# Frames are kept on a schedule of one per period, each due a period after the last one was *due* (not kept),
# so a 6.4 Hz camera at --max-hz 5 gives 5 Hz rather than every second frame (3.2 Hz); a frame up to this fraction
# of the period early still counts as on time, or a 10 Hz camera whose frames arrive 0.199 s apart would also give
# 3.3 Hz. After a pause of more than a period the schedule starts again from the next frame (no burst).
RATE_SLACK = 0.1


class Feed:
    def __init__(self, max_hz: float, heavy: Callable[[str], bool], queue_max: int = 4096):
        if not max_hz > 0:
            raise ValueError(f"max_hz must be > 0, got {max_hz}")
        if queue_max < 1:
            raise ValueError(f"queue_max must be >= 1, got {queue_max}")
        self.period = 1.0 / max_hz
        self.queue_max = queue_max
        self._heavy_fn = heavy
        self._heavy: dict[str, bool] = {}
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._slots: dict[str, tuple[str, Any, Any, int]] = {}
        self._queue: deque[tuple[str, Any, Any, int]] = deque()
        self._due: dict[str, float] = {}
        self.received: Counter[str] = Counter()
        self.rate_skipped: Counter[str] = Counter()
        self.superseded: Counter[str] = Counter()
        self.queue_dropped: Counter[str] = Counter()

    def heavy(self, key: str) -> bool:
        h = self._heavy.get(key)
        if h is None:
            h = self._heavy[key] = bool(self._heavy_fn(key))
        return h

    def offer(self, key: str, payload: Any, attachment: Any, now: float | None = None) -> None:
        """File a sample (never blocks on the sender): payload and attachment as bytes or as the transport's own
        buffers, kept as given. ``now``: a monotonic time, for a replayed clock."""
        now = time.monotonic() if now is None else now
        heavy = self.heavy(key)
        item = (key, payload, attachment, time.time_ns())
        with self._lock:
            self.received[key] += 1
            if heavy:
                due = self._due.get(key)
                if due is not None and now < due - RATE_SLACK * self.period:
                    self.rate_skipped[key] += 1
                    return
                self._due[key] = (due if due is not None and now - due < self.period else now) + self.period
                if key in self._slots:
                    self.superseded[key] += 1
                self._slots[key] = item
            else:
                if len(self._queue) >= self.queue_max:
                    self.queue_dropped[self._queue.popleft()[0]] += 1
                self._queue.append(item)
        self._ready.set()

    def take(self, timeout: float) -> list[tuple[str, Any, Any, int]]:
        """Everything filed since the last call (queued samples first); [] after ``timeout`` s with nothing."""
        if not self._ready.wait(timeout):
            return []
        with self._lock:
            self._ready.clear()
            items = list(self._queue) + list(self._slots.values())
            self._queue.clear()
            self._slots.clear()
        return items

    def counters(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {"received": dict(self.received), "rate_skipped": dict(self.rate_skipped),
                    "superseded": dict(self.superseded), "queue_dropped": dict(self.queue_dropped)}

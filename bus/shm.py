"""Large payloads into shared memory before they are put: one provider per publishing process, reused.

Why: a payload handed to Zenoh as ``bytes`` is copied into Zenoh's own bytes (``ZBytes`` copies bytes and
bytearrays alike), and with shared memory on, the transport then copies those bytes into its own pool
(``transport_optimization``) before it sends a reference. Written once into a buffer of this module's provider,
the payload goes out as that reference with no further copy: for a 1280x720 RGBD frame (6.5 MB) that is one
copy of ~0.5 ms fewer on the publisher's thread (bench/README.md). The provider is made once (mapping its pool
took 40 to 180 ms here) and every payload is a buffer of it; a buffer returns to the pool when the last
subscriber has dropped its sample (the shell copies a sample out in its callback, so that is at once).

Which payloads: those of at least ``SHM_MIN_BYTES``, Zenoh's own threshold for its transport optimisation, so the
same messages travel through shared memory as before, only without the copies. A payload that finds the pool full
(subscribers still holding earlier frames) or the process without shared memory is put as it is: the publisher
never blocks on the pool, and Zenoh then carries it as it did before this module (its own pool, or the socket).
A link without shared memory (another host, TLS) receives the bytes: Zenoh copies a shared buffer out for it.

zenoh-python 1.10 writes into a shared buffer only from ``bytes`` or ``bytearray`` (no buffer protocol), which is
what ``bus.codec.encode`` returns; nothing here looks inside a payload.
"""

from __future__ import annotations

import logging

from bus.session import SHM_POOL_BYTES

log = logging.getLogger(__name__)

# Zenoh's default transport/shared_memory/transport_optimization/message_size_threshold (bytes).
SHM_MIN_BYTES = 3 * 1024


class SharedPayloads:
    """Wraps payloads of at least ``min_bytes`` in buffers of one shared-memory provider, made on first need."""

    def __init__(self, enabled: bool = True, pool_bytes: int = SHM_POOL_BYTES, min_bytes: int = SHM_MIN_BYTES):
        if pool_bytes <= 0 or min_bytes <= 0:
            raise ValueError(f"shared-memory pool ({pool_bytes}) and threshold ({min_bytes}) must be positive")
        self.enabled = enabled
        self.pool_bytes = pool_bytes
        self.min_bytes = min_bytes
        self._provider = None
        self.providers_made = 0
        self.shared = 0  # payloads sent as a shared buffer
        self.fallbacks = 0  # large payloads put as they were (pool full, or no shared memory here)

    def prepare(self) -> None:
        """Makes the provider now, so that the first large payload does not pay for mapping the pool."""
        if self.enabled and self._provider is None:
            import zenoh.shm

            try:
                self._provider = zenoh.shm.ShmProvider.default_backend(self.pool_bytes)
            except Exception as e:  # no /dev/shm, or no room: the payloads go as bytes, as without this module
                log.warning("shared memory unavailable (%s); large payloads go as plain bytes", e)
                self.enabled = False
                return
            self.providers_made += 1

    def wrap(self, payload: bytes | bytearray):
        """``payload`` as a shared buffer (a ``zenoh.ZBytes``) when it is large enough and the pool has room,
        else ``payload`` itself."""
        n = len(payload)
        if not self.enabled or n < self.min_bytes:
            return payload
        self.prepare()
        if not self.enabled:
            self.fallbacks += 1
            return payload
        import zenoh
        import zenoh.shm

        try:
            # If the pool looks full: reclaim the buffers subscribers have released, then, if the free space is
            # there but in pieces (payloads of several sizes), join it; once each, never waiting.
            buf = self._provider.alloc(n, zenoh.shm.GarbageCollect(alt_policy=zenoh.shm.Defragment()))
        except Exception:  # the pool is full (or smaller than the payload): never block the publisher on it
            self.fallbacks += 1
            return payload
        buf[0:n] = payload
        self.shared += 1
        return zenoh.ZBytes(buf)

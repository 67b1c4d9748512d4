"""The client side of the Foxglove WebSocket protocol, as the Foxglove app speaks it to the SDK's server
(subprotocol ``foxglove.sdk.v1``): JSON text frames for ``serverInfo``, ``advertise`` and ``status``, a
``subscribe`` request, and binary ``messageData`` frames (opcode 1, subscription id u32, log time u64, payload;
little endian)."""

from __future__ import annotations

import base64
import json
import socket
import struct
import time

from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


class FoxgloveClient:
    def __init__(self, url: str, timeout: float = 10.0, rcvbuf: int | None = None):
        # Entered by hand: the connection outlives this call (closed by close()). The client's reader stops at 16
        # unread frames (websockets' default max_queue), so a client that reads nothing really stalls the socket;
        # its close frame then waits behind them, hence the short close timeout.
        # ``rcvbuf``: a small kernel receive buffer, so that a client that reads nothing backs up the server
        # within a fraction of a second instead of after megabytes.
        sock = None
        if rcvbuf is not None:
            host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            sock.settimeout(timeout)
            sock.connect((host, int(port)))
            sock.settimeout(None)
        self._connection = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=timeout, max_size=None,
                                   close_timeout=0.5, sock=sock)
        self.ws = self._connection.__enter__()
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}  # id -> advertised channel
        self.statuses: list[dict] = []
        self._subs: dict[int, int] = {}  # subscription id -> channel id

    @property
    def subprotocol(self) -> str | None:
        return self.ws.subprotocol

    def by_topic(self) -> dict[str, dict]:
        return {c["topic"]: c for c in self.channels.values()}

    def _json(self, msg: dict) -> None:
        op = msg.get("op")
        if op == "serverInfo":
            self.server_info = msg
        elif op == "advertise":
            for c in msg["channels"]:
                self.channels[c["id"]] = c
        elif op == "unadvertise":
            for cid in msg["channelIds"]:
                self.channels.pop(cid, None)
        elif op == "status":
            self.statuses.append(msg)

    def recv(self, timeout: float):
        """One frame: (channel, log_time, payload) for message data, None for a JSON one (handled)."""
        frame = self.ws.recv(timeout=timeout)
        if isinstance(frame, str):
            self._json(json.loads(frame))
            return None
        if frame[0] != OP_MESSAGE_DATA:
            return None
        sub, log_time = struct.unpack_from("<IQ", frame, 1)
        return self.channels[self._subs[sub]], log_time, frame[13:]

    def wait_for_topics(self, topics: set[str], timeout: float) -> None:
        t_end = time.monotonic() + timeout
        while not topics <= set(self.by_topic()):
            left = t_end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"not advertised within {timeout} s: {sorted(topics - set(self.by_topic()))}")
            try:
                self.recv(timeout=left)
            except TimeoutError:
                pass

    def subscribe(self, topics) -> None:
        by = self.by_topic()
        subs = []
        for t in topics:
            sid = len(self._subs) + 1
            self._subs[sid] = by[t]["id"]
            subs.append({"id": sid, "channelId": by[t]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


def schema_bytes(channel: dict) -> bytes:
    """The schema as bytes: protobuf schemas travel base64-encoded (a FileDescriptorSet), JSON ones as text."""
    if channel.get("schemaEncoding") == "protobuf" or channel["encoding"] == "protobuf":
        return base64.b64decode(channel["schema"])
    return channel["schema"].encode()

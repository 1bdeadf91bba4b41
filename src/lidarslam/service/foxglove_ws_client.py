"""A minimal client of the Foxglove WebSocket protocol, for tests and benchmarks of :mod:`foxglove_live`.

It subscribes to every advertised channel whose topic a predicate accepts and records each message with the time
it arrived (``time.monotonic()``). Protocol: https://github.com/foxglove/ws-protocol (JSON text frames for
``advertise``/``subscribe``; binary ``messageData``: opcode 0x01, subscription id u32, log time u64 ns, payload).
"""

from __future__ import annotations

import asyncio
import base64
import json
import re
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
_MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


@dataclass(frozen=True)
class Received:
    topic: str
    log_time_ns: int
    payload: bytes
    arrived_s: float  # time.monotonic()


class FoxgloveWsClient:
    """``with FoxgloveWsClient(url, accept) as client:`` collects messages in ``client.messages`` (thread-safe)."""

    def __init__(self, url: str, accept: Callable[[str], bool] = lambda topic: True) -> None:
        self.url, self.accept = url, accept
        self.messages: list[Received] = []
        self.channels: dict[int, dict[str, Any]] = {}  # channel id -> advertisement
        self._subs: dict[int, int] = {}  # subscription id -> channel id
        self._ready: set[str] = set()  # topics advertised, and subscribed when accepted
        self._lock = threading.Lock()
        self._loop = asyncio.new_event_loop()
        self._connected = threading.Event()
        self._done: asyncio.Future[None] | None = None
        self._thread = threading.Thread(target=self._loop.run_until_complete, args=(self._main(),), daemon=True)
        self.error: BaseException | None = None
        self.statuses: list[str] = []  # the server's status messages (errors such as an unknown channel)

    def __enter__(self) -> FoxgloveWsClient:
        self._thread.start()
        if not self._connected.wait(10):
            raise TimeoutError(f"no connection to {self.url}: {self.error!r}")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._done is not None:
            self._loop.call_soon_threadsafe(self._done.set_result, None)
        self._thread.join(timeout=5)

    def received(self, topic: str) -> list[Received]:
        with self._lock:
            return [m for m in self.messages if m.topic == topic]

    def wait_for(self, topic: str, count: int = 1, timeout_s: float = 10.0) -> list[Received]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.received(topic)
            if len(got) >= count:
                return got
            time.sleep(0.01)
        raise TimeoutError(f"{len(self.received(topic))} of {count} messages on {topic} within {timeout_s} s")

    def wait_advertised(self, topic: str, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        """Until ``topic`` is advertised and (when accepted) the subscription to it sent."""
        while topic not in self._ready:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{topic} was not advertised within {timeout_s} s")
            time.sleep(0.01)

    def decode(self, message: Received) -> Any:
        """The protobuf message, built from the channel's advertised schema (a FileDescriptorSet)."""
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        ad = next(c for c in self.channels.values() if c["topic"] == message.topic)
        files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ad["schema"]))
        pool = descriptor_pool.DescriptorPool()
        for f in files.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ad["schemaName"]))
        return cls.FromString(message.payload)

    async def _main(self) -> None:
        import websockets

        self._done = self._loop.create_future()
        try:
            async with websockets.connect(self.url, subprotocols=list(SUBPROTOCOLS),  # type: ignore[arg-type]
                                          max_size=None) as ws:
                self._connected.set()
                reader = asyncio.ensure_future(self._read(ws))
                await asyncio.wait([reader, self._done], return_when=asyncio.FIRST_COMPLETED)
                reader.cancel()
        except Exception as err:  # reported by __enter__ or left in .error
            self.error = err
            self._connected.set()

    async def _read(self, ws: Any) -> None:
        async for frame in ws:
            now = time.monotonic()
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "status":
                    self.statuses.append(str(msg.get("message", "")))
                    unknown = re.match(r"Unknown channel ID: (\d+)", str(msg.get("message", "")))
                    if unknown and int(unknown.group(1)) in self.channels:
                        # advertised but not yet subscribable (foxglove-sdk 0.30 under load): ask again
                        await asyncio.sleep(0.05)
                        await self._subscribe(ws, [int(unknown.group(1))])
                elif msg.get("op") == "unadvertise":
                    for cid in msg.get("channelIds", []):
                        self.channels.pop(cid, None)
                elif msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        self.channels[ch["id"]] = ch
                    await self._subscribe(ws, [ch["id"] for ch in msg["channels"] if self.accept(ch["topic"])])
                    self._ready.update(ch["topic"] for ch in msg["channels"])
            elif frame and frame[0] == _MESSAGE_DATA:
                _, sub_id, log_time = _HEADER.unpack_from(frame)
                channel = self.channels.get(self._subs[sub_id])
                if channel is not None:
                    with self._lock:
                        self.messages.append(Received(channel["topic"], log_time, bytes(frame[_HEADER.size:]), now))

    async def _subscribe(self, ws: Any, channel_ids: list[int]) -> None:
        subs = []
        for cid in channel_ids:
            sub_id = len(self._subs) + 1
            self._subs[sub_id] = cid
            subs.append({"id": sub_id, "channelId": cid})
        if subs:
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

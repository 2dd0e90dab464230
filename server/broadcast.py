"""Fan-out of stream messages to WebSocket clients with per-client bounded queues.

Producers (the scanner worker thread, REST handlers in the thread pool) call
:meth:`Hub.publish` from any thread with a message of :mod:`server.schemas.stream` (a model,
or its dict): it gets a sequence number, is encoded to JSON once (the one encoder,
:func:`afmcore.jsonout.dumps`: NaN → null, NumPy arrays as lists), and is handed to the event loop, which puts it on every client's queue without
waiting. A full queue drops its *oldest* message and counts the drop, so a slow client
never blocks the scanner or the other clients; a client that dropped anything is sent a
fresh snapshot before its next message so that it is back in sync.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
from dataclasses import dataclass, field

from pydantic import BaseModel

from afmcore.jsonout import dumps

__all__ = ["Hub", "StreamClient"]


@dataclass(eq=False)
class StreamClient:
    queue: asyncio.Queue
    id: int
    sent: int = 0
    dropped: int = 0
    dropped_lines: int = 0
    needs_sync: bool = False
    info: dict = field(default_factory=dict)


class Hub:
    def __init__(self, queue_size: int = 512):
        self.queue_size = int(queue_size)
        self._clients: set[StreamClient] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._seq = itertools.count(1)
        self._line_seq = itertools.count(1)
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self.published = 0
        self.total_dropped = 0

    # --- loop binding ---------------------------------------------------------------------
    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    @property
    def bound(self) -> bool:
        return self._loop is not None and not self._loop.is_closed()

    # --- producers (any thread) -----------------------------------------------------------
    def next_line_seq(self) -> int:
        with self._lock:
            return next(self._line_seq)

    def publish(self, message: dict | BaseModel) -> int:
        """Queue ``message`` for every client; returns its ``seq`` (thread-safe)."""
        with self._lock:
            seq = next(self._seq)
            self.published += 1
        if isinstance(message, BaseModel):
            message = message.model_dump()
        message = {**message, "seq": seq}
        if not self._clients:
            return seq
        text = dumps(message).decode("utf-8")
        is_line = message.get("type") == "line"
        loop = self._loop
        if loop is None or loop.is_closed():
            return seq
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._fanout(text, is_line)
        else:
            try:
                loop.call_soon_threadsafe(self._fanout, text, is_line)
            except RuntimeError:  # loop closed meanwhile
                pass
        return seq

    # --- event-loop side ------------------------------------------------------------------
    def _fanout(self, text: str, is_line: bool) -> None:
        for c in list(self._clients):
            q = c.queue
            if q.full():
                try:
                    old = q.get_nowait()
                    c.dropped += 1
                    self.total_dropped += 1
                    if old[1]:
                        c.dropped_lines += 1
                    c.needs_sync = True
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait((text, is_line))

    def register(self, **info) -> StreamClient:
        c = StreamClient(
            queue=asyncio.Queue(maxsize=self.queue_size), id=next(self._ids), info=info
        )
        self._clients.add(c)
        return c

    def unregister(self, c: StreamClient) -> None:
        self._clients.discard(c)

    def stats(self) -> dict:
        return {
            "clients": [
                {
                    "id": c.id,
                    "sent": c.sent,
                    "dropped": c.dropped,
                    "dropped_lines": c.dropped_lines,
                    "queued": c.queue.qsize(),
                }
                for c in sorted(self._clients, key=lambda c: c.id)
            ],
            "n_clients": len(self._clients),
            "published": self.published,
            "total_dropped": self.total_dropped,
            "queue_size": self.queue_size,
        }

"""The bridge daemon: one TCP client at a time, blocks through a DAQ driver, fail-safe.

Fail-safe rules (docs/bridge-protocol.md §Fail-safe):

* any message from the client counts as a heartbeat; if none arrives for
  ``heartbeat_timeout_s``, or the link drops, the daemon ramps every output to 0 V over
  ``ramp_s`` and holds them there — the bound is timeout + watchdog period + ramp;
* after a fail-safe or a reconnect nothing is replayed: a block is only ever run from a
  ``run_block`` message received on the live link, and a new link must say ``hello``
  (and ``configure``) before it may run blocks.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import numpy as np

from bridge import protocol as P
from bridge.drivers.base import DaqDriver

log = logging.getLogger("afmtune.bridge")


class BridgeDaemon:
    def __init__(
        self,
        driver: DaqDriver,
        host: str = "127.0.0.1",
        port: int = 7700,
        heartbeat_timeout_s: float = 0.5,
        ramp_s: float = 0.05,
        max_block_samples: int = 2_000_000,
    ) -> None:
        if not (0.01 <= heartbeat_timeout_s <= 60):
            raise ValueError("heartbeat_timeout_s: must be in [0.01, 60]")
        if not (0.0 <= ramp_s <= 5):
            raise ValueError("ramp_s: must be in [0, 5]")
        self.driver = driver
        self.host = host
        self.port = port
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.ramp_s = ramp_s
        self.max_block_samples = max_block_samples
        self.device_info: dict = {}
        self.safe = True  # outputs at 0 V
        self.failsafe_count = 0
        self.last_applied: dict | None = None  # what the last configure applied
        self.blocks_run = 0
        self._busy = asyncio.Lock()
        self._client_active = False
        self._server: asyncio.AbstractServer | None = None
        self._handlers: set[asyncio.Task] = set()
        self._drive_lock = None  # threading lock around driver calls

    # -- lifecycle -------------------------------------------------------------------
    async def start(self) -> None:
        import threading

        self._drive_lock = threading.Lock()
        self.device_info = self.driver.open()
        self._server = await asyncio.start_server(self._handle, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("bridge listening on %s:%d (driver %s)", self.host, self.port, self.driver.name)

    async def serve_forever(self) -> None:
        if self._server is None:
            await self.start()
        async with self._server:
            await self._server.serve_forever()

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in list(self._handlers):
            task.cancel()
        if self._handlers:
            await asyncio.gather(*self._handlers, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()
        await self._fail_safe("daemon stopping")
        self.driver.close()

    # -- fail-safe -------------------------------------------------------------------
    async def _fail_safe(self, reason: str) -> None:
        if self.safe:
            return
        log.warning("fail-safe: %s — ramping outputs to 0 V over %.3f s", reason, self.ramp_s)
        await asyncio.to_thread(self._locked, self.driver.ramp_to_zero, self.ramp_s)
        self.safe = True
        self.failsafe_count += 1

    def _locked(self, fn, *args):
        with self._drive_lock:
            return fn(*args)

    # -- one client ------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        if self._client_active:
            writer.write(
                P.encode(
                    {"type": P.ERROR, "code": "busy", "message": "another client is connected"}
                )
            )
            await writer.drain()
            writer.close()
            return
        self._client_active = True
        me = asyncio.current_task()
        self._handlers.add(me)
        log.info("client connected: %s", peer)
        state = {"hello": False, "configured": False, "last_seen": time.monotonic()}
        send_lock = asyncio.Lock()
        block_task: asyncio.Task | None = None

        async def send(header, arrays=None):
            async with send_lock:
                writer.write(P.encode(header, arrays))
                await writer.drain()

        seq = None  # the request being answered; fail() replies to it

        async def fail(code: str, message: str) -> None:
            await send({"type": P.ERROR, "seq": seq, "code": code, "message": message})

        async def watchdog():
            period = min(0.05, self.heartbeat_timeout_s / 4)
            while True:
                await asyncio.sleep(period)
                if time.monotonic() - state["last_seen"] > self.heartbeat_timeout_s:
                    await self._fail_safe("heartbeat timeout")
                    state["configured"] = False  # must reconfigure before driving again

        wd = asyncio.create_task(watchdog())
        try:
            while True:
                header, arrays = await P.read_message(reader)
                state["last_seen"] = time.monotonic()
                kind = header["type"]
                seq = header.get("seq")
                if kind == P.HEARTBEAT:
                    await send({"type": P.HEARTBEAT_ACK, "seq": seq, "safe": self.safe})
                elif kind == P.HELLO:
                    if header.get("protocol_version") != P.PROTOCOL_VERSION:
                        await fail("version", f"protocol_version must be {P.PROTOCOL_VERSION}")
                        continue
                    state["hello"] = True
                    await send(
                        {
                            "type": P.HELLO_ACK,
                            "seq": seq,
                            "protocol_version": P.PROTOCOL_VERSION,
                            "device": self.device_info,
                            "heartbeat_timeout_s": self.heartbeat_timeout_s,
                            "ramp_s": self.ramp_s,
                            "safe": self.safe,
                        }
                    )
                elif kind == P.CONFIGURE:
                    if not state["hello"]:
                        await fail("order", "hello first")
                        continue
                    fs = header.get("sample_rate_hz")
                    if not isinstance(fs, int | float) or not (1e3 <= fs <= 10e6):
                        await fail("bad_request", "sample_rate_hz: must be in [1e3, 1e7]")
                        continue
                    if block_task is not None and not block_task.done():
                        await fail("busy", "a block or configure is running")
                        continue
                    # off the read loop: heartbeats keep flowing while the device configures
                    block_task = asyncio.create_task(
                        self._configure(header, float(fs), state, send)
                    )
                elif kind == P.RUN_BLOCK:
                    if not state["configured"]:
                        await fail(
                            "order", "configure before run_block (required again after a fail-safe)"
                        )
                        continue
                    if block_task is not None and not block_task.done():
                        await fail("busy", "a block or configure is running")
                        continue
                    err = self._check_block(arrays)
                    if err:
                        await fail("bad_request", err)
                        continue
                    block_task = asyncio.create_task(self._run_block(header, arrays, send))
                elif kind == P.SAFE:
                    await self._fail_safe("client request")
                    await send(
                        {"type": P.SAFE_ACK, "seq": seq, "outputs_v": self.driver.outputs_v()}
                    )
                elif kind == P.STATUS:
                    await send(
                        {
                            "type": P.STATUS_ACK,
                            "seq": seq,
                            "safe": self.safe,
                            "failsafe_count": self.failsafe_count,
                            "blocks_run": self.blocks_run,
                            "configured": state["configured"],
                            "last_configure": self.last_applied,
                            "outputs_v": self.driver.outputs_v(),
                        }
                    )
                else:
                    await fail("bad_request", f"type: {kind!r} is not a request")
        except (asyncio.IncompleteReadError, ConnectionError):
            log.warning("link to %s dropped", peer)
        except P.ProtocolError as exc:
            log.warning("protocol error from %s: %s", peer, exc)
            with contextlib.suppress(Exception):
                await send({"type": P.ERROR, "code": "protocol", "message": str(exc)})
        finally:
            wd.cancel()
            if block_task is not None and not block_task.done():
                with contextlib.suppress(BaseException):
                    await block_task
            await self._fail_safe("link closed")
            self._client_active = False
            self._handlers.discard(me)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def _check_block(self, arrays: dict[str, np.ndarray]) -> str | None:
        need = ("x_ref_v", "u_ff_v", "y_v")
        for name in need:
            if name not in arrays:
                return f"{name}: missing array"
        n = len(arrays["x_ref_v"])
        if not (1 <= n <= self.max_block_samples):
            return f"x_ref_v: length must be in [1, {self.max_block_samples}]"
        for name in need:
            if len(arrays[name]) != n:
                return f"{name}: length {len(arrays[name])} differs from x_ref_v ({n})"
        return None

    async def _configure(self, header, fs: float, state: dict, send) -> None:
        seq = header.get("seq")
        try:
            applied = await asyncio.to_thread(
                self._locked, self.driver.configure, fs, header.get("controller")
            )
        except (ValueError, TypeError, KeyError) as exc:
            with contextlib.suppress(Exception):
                await send(
                    {"type": P.ERROR, "seq": seq, "code": "bad_request", "message": str(exc)}
                )
            return
        state["configured"] = True
        self.last_applied = {"applied": applied, "controller": header.get("controller")}
        with contextlib.suppress(Exception):
            await send({"type": P.CONFIGURE_ACK, "seq": seq, "applied": applied})

    async def _run_block(self, header, arrays, send) -> None:
        seq = header.get("seq")
        try:
            self.safe = False
            res = await asyncio.to_thread(
                self._locked,
                self.driver.run_block,
                arrays["x_ref_v"],
                arrays["u_ff_v"],
                arrays["y_v"],
            )
        except Exception as exc:  # a driver fault: report, and fail safe
            log.exception("driver fault")
            await self._fail_safe(f"driver fault: {exc}")
            with contextlib.suppress(Exception):
                await send({"type": P.ERROR, "seq": seq, "code": "driver", "message": str(exc)})
            return
        self.blocks_run += 1
        out = {"x_hat_v": res.x_hat_v, "v_z_v": res.v_z_v}
        if res.u_v is not None:
            out["u_v"] = res.u_v
        with contextlib.suppress(Exception):
            await send(
                {
                    "type": P.BLOCK_DATA,
                    "seq": seq,
                    "block_id": header.get("block_id"),
                    "saturated_samples": int(res.saturated_samples),
                    "info": res.info,
                },
                out,
            )


def run_daemon(
    driver: DaqDriver, host: str, port: int, heartbeat_timeout_s: float = 0.5, ramp_s: float = 0.05
) -> None:
    """Blocking entry point used by ``afmtune bridge``."""

    async def main():
        d = BridgeDaemon(driver, host, port, heartbeat_timeout_s, ramp_s)
        await d.start()
        print(f"afmtune bridge: listening on {d.host}:{d.port} (driver {driver.name})", flush=True)
        try:
            await d.serve_forever()
        finally:
            await d.stop()

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(main())

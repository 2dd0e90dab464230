"""bench/ui_latency_watchers.py's non-rendering second client: it is a viser client that
receives what the server sends to every browser (so that the benchmark's "ws_reader"
configuration loads the dashboard as a browser would, without drawing). No timing here."""

from __future__ import annotations

import time

import pytest

watchers = pytest.importorskip("bench.ui_latency_watchers")


def _messages(frame: bytes) -> list[dict]:
    """The messages of one frame of viser's wire format: two little-endian uint64 (the
    msgpack's size, its compressed size), then the zstd-compressed msgpack (binary
    buffers, which follow it, are not needed here)."""
    import msgspec
    import zstandard

    n = int.from_bytes(frame[:8], "little")
    packed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + packed], max_output_size=n)
    return list(msgspec.msgpack.decode(inner)["messages"])


def _updated_to(frames: list, text: str) -> bool:
    return any(
        m.get("type") == "GuiUpdateMessage" and text in (m.get("updates") or {}).values()
        for f in list(frames)
        for m in _messages(f)
    )


def test_the_ws_reader_receives_the_servers_gui_updates():
    import viser

    from frontend.testing import free_port

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        note = server.gui.add_markdown("before")
        with watchers.ws_reader(f"http://127.0.0.1:{server.get_port()}", keep=True) as got:
            deadline = time.monotonic() + 10
            while not server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert server.get_clients(), "the reader never became a viser client"
            marker = "ws-reader-marker-7f3a"
            note.content = marker  # an update broadcast to every client
            while time.monotonic() < deadline:
                if _updated_to(got["kept"], marker):
                    break
                time.sleep(0.05)
            else:
                pytest.fail(f"the update never reached the reader ({got['frames']} frames)")
            assert got["frames"] == len(got["kept"]) and got["bytes"] > len(marker)
    finally:
        server.stop()

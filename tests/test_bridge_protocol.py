"""Bridge protocol framing and the daemon's fail-safe, with an in-test recording driver."""

import socket
import struct
import time

import numpy as np
import pytest

from afmcore.pipeline.device import BlockResult
from bridge import protocol as P
from bridge.client import BridgeClient, BridgeError, BridgeUnavailable, parse_bridge_url
from bridge.daemon import BridgeDaemon
from tests.helpers import serving_daemon


class RecordingDriver:
    """A BridgeDriver: x̂ = 0.5·x_ref + u_ff; V_z = y. Records every output value it 'writes'."""

    name = "recording"
    output_limit_v = 10.0
    sensor_um_per_v = 18.9
    y_um_per_v = 1.0

    def __init__(self):
        self.log: list[tuple[float, float, float, float]] = []  # (t, x_ref, u_ff, y)
        self.last = {"x_ref": 0.0, "u_ff": 0.0, "y": 0.0}
        self.sample_rate_hz = 10_000.0
        self.configured = []

    def open(self):
        return {}

    def close(self):
        pass

    def set_sample_rate(self, sample_rate_hz):
        self.sample_rate_hz = sample_rate_hz

    def design_from_wire(self, controller):
        return dict(controller)  # a stand-in design: the fields as received

    def configure(self, design, closed_loop):
        self.configured.append((design, closed_loop))

    def run_block(self, x_ref_v, u_ff_v, y_v):
        now = time.monotonic()
        for a, b, c in zip(x_ref_v[-3:], u_ff_v[-3:], y_v[-3:], strict=True):
            self.log.append((now, a, b, c))
        self.last = {"x_ref": float(x_ref_v[-1]), "u_ff": float(u_ff_v[-1]), "y": float(y_v[-1])}
        return BlockResult(x_hat_v=0.5 * x_ref_v + u_ff_v, v_z_v=np.array(y_v))

    def ramp_to_zero(self, duration_s):
        start = dict(self.last)
        for frac in np.linspace(1, 0, 11):
            self.log.append(
                (time.monotonic(), start["x_ref"] * frac, start["u_ff"] * frac, start["y"] * frac)
            )
            time.sleep(duration_s / 10)
        self.last = {k: 0.0 for k in self.last}

    def outputs_v(self):
        return dict(self.last)


@pytest.fixture
def daemon():
    driver = RecordingDriver()
    d = BridgeDaemon(driver, "127.0.0.1", 0, heartbeat_timeout_s=0.3, ramp_s=0.02)
    with serving_daemon(d):
        yield d, driver


def test_frame_round_trip():
    x = np.linspace(-1, 1, 7)
    frame = P.encode({"type": P.RUN_BLOCK, "seq": 3, "block_id": "a"}, {"x_ref_v": x, "u_ff_v": -x})
    header, arrays = P.decode(frame)
    assert header["seq"] == 3 and header["arrays"] == [
        {"name": "x_ref_v", "n": 7},
        {"name": "u_ff_v", "n": 7},
    ]
    np.testing.assert_allclose(arrays["x_ref_v"], x, rtol=1e-7)
    np.testing.assert_allclose(arrays["u_ff_v"], -x, rtol=1e-7)
    # layout: magic, version, uint32 LE lengths, then JSON, then float32 LE samples
    magic, ver, hlen, plen = struct.unpack("<4sBII", frame[:13])
    assert magic == b"AFMB" and ver == P.PROTOCOL_VERSION and plen == 2 * 7 * 4
    assert np.frombuffer(frame[13 + hlen : 13 + hlen + 28], "<f4")[0] == pytest.approx(-1.0)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda f: b"XXXX" + f[4:], "magic"),
        (lambda f: f[:4] + bytes([9]) + f[5:], "version"),
        (lambda f: f[:-4], "length"),
    ],
)
def test_bad_frames(mutate, match):
    frame = P.encode({"type": P.HEARTBEAT, "seq": 1}, {"a": np.ones(3)})
    with pytest.raises(P.ProtocolError, match=match):
        P.decode(mutate(frame))


def test_non_finite_is_refused():
    with pytest.raises(P.ProtocolError, match="x"):
        P.encode({"type": P.RUN_BLOCK}, {"x": np.array([1.0, np.nan])})
    with pytest.raises(P.ProtocolError, match="header"):
        P.encode({"type": P.CONFIGURE, "sample_rate_hz": float("inf")})
    raw_nan = b'{"type":"configure","sample_rate_hz":NaN}'
    with pytest.raises(P.ProtocolError, match="NaN"):
        P.decode_body(raw_nan, b"")


def test_parse_bridge_url():
    assert parse_bridge_url("bridge://bridge:7700") == ("bridge", 7700)
    for bad in ("tcp://x:1", "bridge://x", "bridge://:80", "bridge://x:99999"):
        with pytest.raises(ValueError, match="scanner"):
            parse_bridge_url(bad)


def test_block_round_trip_and_order(daemon):
    d, driver = daemon
    c = BridgeClient("127.0.0.1", d.port)
    c.connect()
    try:
        with pytest.raises(BridgeError, match="order"):
            c.run_block(np.zeros(4), np.zeros(4), np.zeros(4))
        with pytest.raises(BridgeError, match="sample_rate_hz"):
            c.configure(5.0, None)  # bad input is refused with the field named
        c.configure(10_000.0, {"kc": 1.0})
        assert driver.configured == [({"kc": 1.0}, True)]  # no mode: the loop closes (v2)
        x = np.linspace(0, 1, 100)
        reply, arrs = c.run_block(x, np.full(100, 0.25), np.full(100, 0.1), block_id=7)
        assert reply["block_id"] == 7
        np.testing.assert_allclose(arrs["x_hat_v"], 0.5 * x + 0.25, rtol=1e-6)
        with pytest.raises(BridgeError, match="u_ff_v"):
            c.run_block(np.zeros(4), np.zeros(3), np.zeros(4))
    finally:
        c.close()


def _raw_request(sock, header, arrays=None):
    sock.sendall(P.encode(header, arrays))
    while True:  # skip nothing but the reply to this seq
        reply, arrs = P.read_message_sync(sock)
        if reply.get("seq") == header["seq"]:
            return reply, arrs


def test_heartbeats_stop_outputs_ramp_to_zero(daemon):
    d, driver = daemon
    # a client that speaks the protocol by hand, so that its heartbeats can stop while
    # its socket stays open (a hung peer)
    s = socket.create_connection(("127.0.0.1", d.port), timeout=5)
    try:
        assert P.read_message_sync(s)[0]["type"] == P.CHALLENGE
        hello = {"type": P.HELLO, "seq": 1, "protocol_version": P.PROTOCOL_VERSION}
        assert _raw_request(s, hello)[0]["type"] == P.HELLO_ACK
        assert (
            _raw_request(s, {"type": P.CONFIGURE, "seq": 2, "sample_rate_hz": 1e4})[0]["type"]
            == P.CONFIGURE_ACK
        )
        block = {"x_ref_v": np.full(10, 2.0), "u_ff_v": np.full(10, 1.0), "y_v": np.full(10, 0.5)}
        assert _raw_request(s, {"type": P.RUN_BLOCK, "seq": 3}, block)[0]["type"] == P.BLOCK_DATA
        assert driver.outputs_v()["x_ref"] == 2.0
        for seq in range(4, 14):  # 0.5 s of heartbeats keep it alive
            _raw_request(s, {"type": P.HEARTBEAT, "seq": seq})
            time.sleep(0.05)
        assert driver.outputs_v()["x_ref"] == 2.0 and d.failsafe_count == 0
        # the heartbeats stop; the socket stays open
        t_stop = time.monotonic()
        deadline = t_stop + 2.0
        while driver.outputs_v()["x_ref"] != 0.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        elapsed = time.monotonic() - t_stop
        assert driver.outputs_v() == {"x_ref": 0.0, "u_ff": 0.0, "y": 0.0}
        # bound: heartbeat timeout 0.3 s + watchdog ≤ 0.075 s + ramp 0.02 s, plus generous
        # slack for a loaded CI machine (the point is "bounded", not a speed goal)
        assert elapsed < 0.3 + 0.075 + 0.02 + 1.5
        # the last recorded samples descend to exactly 0 V and stay there
        assert driver.log[-1][1:] == (0.0, 0.0, 0.0)
        # the daemon marks itself safe on its loop once the ramp's thread has returned,
        # just after the driver's last sample: wait for that (bounded), not for a sleep
        while not d.safe and time.monotonic() < deadline + 1.0:
            time.sleep(0.01)
        assert d.safe and d.failsafe_count == 1
        # after a fail-safe the link must configure again: no stale state is replayed
        reply, _ = _raw_request(s, {"type": P.RUN_BLOCK, "seq": 20}, block)
        assert reply["type"] == P.ERROR and reply["code"] == "order"
        assert "configure" in reply["message"]
    finally:
        s.close()


def test_link_drop_fails_safe_and_client_reports(daemon):
    d, driver = daemon
    events = []
    c = BridgeClient("127.0.0.1", d.port, on_link_change=lambda up, why: events.append(up))
    c.connect()
    c.configure(10_000.0, None)
    c.run_block(np.full(10, 1.5), np.zeros(10), np.zeros(10))
    c.drop("test: the wire goes away")  # no "safe" sent: the daemon fails safe by itself
    deadline = time.monotonic() + 2
    while driver.outputs_v()["x_ref"] != 0.0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert driver.outputs_v()["x_ref"] == 0.0
    deadline = time.monotonic() + 2
    while c.connected and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not c.connected and events == [True, False]
    with pytest.raises(BridgeUnavailable):
        c.run_block(np.ones(4), np.ones(4), np.ones(4))
    # reconnect works and needs a fresh configure
    c2 = BridgeClient("127.0.0.1", d.port)
    c2.connect()
    c2.configure(10_000.0, None)
    c2.run_block(np.ones(4), np.ones(4), np.ones(4))
    c2.close()


def test_second_client_is_refused(daemon):
    d, _ = daemon
    c = BridgeClient("127.0.0.1", d.port)
    c.connect()
    try:
        c2 = BridgeClient("127.0.0.1", d.port)
        with pytest.raises((BridgeError, BridgeUnavailable)):
            c2.connect(timeout_s=1.0)
    finally:
        c.close()


def test_slow_configure_does_not_starve_heartbeats(daemon):
    d, driver = daemon
    orig = driver.set_sample_rate

    def slow(fs):
        time.sleep(0.9)  # longer than the 0.3 s heartbeat timeout
        return orig(fs)

    driver.set_sample_rate = slow
    c = BridgeClient("127.0.0.1", d.port, heartbeat_period_s=0.05, link_timeout_s=0.5)
    c.connect()
    try:
        c.configure(10_000.0, None)
        assert c.connected  # replies kept flowing during the slow configure
        before = d.failsafe_count
        c.run_block(np.ones(4), np.ones(4), np.ones(4))
        assert d.failsafe_count == before
    finally:
        c.close()

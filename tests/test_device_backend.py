"""Issue 10, server side: one DeviceBackend over a scan device (plan → run_block → measure).

A fake recording device (an ideal linear scanner whose blocks are recorded) shows what the
backend sends and how it measures; a fake link shows that a LinkLost faults the scan as a
link loss and that the scan resumes after the reconnect; the twin through DeviceBackend
agrees with TwinScanner at 150 Hz in mode "inv".
"""

from __future__ import annotations

import dataclasses
import math
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from afmcore.models import paper_scanner_profile
from afmcore.pipeline import BlockResult, LinePlanner
from server.scanner.base import FrameSpec, LineCommand, LinkLost
from server.scanner.device_backend import DeviceBackend
from server.schemas.controller import paper_controller
from server.schemas.scan import ScanSettings
from server.testing import make_app

API = "/api/v1"
FS = 100_000.0
PROFILE = paper_scanner_profile()
K0 = PROFILE.g_position.dc_gain()
K_TRUE = 1.25 * K0  # the fake scanner's real DC gain differs from the model's
TRACK = 0.99  # the fake closed loop reaches 99 % of x_opt
METRIC_KEYS = {
    "e_max_pct",
    "e_rms_pct",
    "e_s_db",
    "e_n_db",
    "f_n_hz",
    "harmonic",
    "frame_e_max_pct",
    "frame_e_rms_pct",
    "metrics_on",
}


class FakeDevice:
    """An ideal linear scanner: open loop x = K_TRUE·u_ff, closed loop x = TRACK·x̂_ref/0.053;
    the deflection is the sample index (so the image row is known by hand)."""

    sample_rate_hz = FS
    sensor_um_per_v = 20.0
    y_um_per_v = 2.0

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.closed = False

    def configure(self, design, closed_loop: bool) -> None:
        self.calls.append(("configure", design, closed_loop))
        self.closed = closed_loop

    def run_block(self, x_ref_v, u_ff_v, y_v) -> BlockResult:
        self.calls.append(("block", np.array(x_ref_v), np.array(u_ff_v), np.array(y_v)))
        if self.closed:
            x = TRACK * np.asarray(x_ref_v) / PROFILE.reference_scale
        else:
            x = K_TRUE * np.asarray(u_ff_v)
        n = len(x_ref_v)
        return BlockResult(
            x_hat_v=x / self.sensor_um_per_v,
            v_z_v=np.arange(n, dtype=float),
            saturation={"drive_clip": 1},
        )

    def ramp_to_zero(self, duration_s: float) -> None:
        self.calls.append(("ramp", duration_s))
        self.closed = False

    def blocks(self) -> list[tuple]:
        return [c for c in self.calls if c[0] == "block"]

    def configures(self) -> list[tuple]:
        return [c for c in self.calls if c[0] == "configure"]


def _cmd(frame, line, mode="inv", rate=50.0, **ctrl):
    c = paper_controller().model_copy(update={"mode": mode, **ctrl})
    scan = ScanSettings(
        scan_rate_hz=rate, scan_size_um=frame.scan_size_um, pixels=frame.pixels, seed=frame.seed
    )
    return LineCommand(frame=frame, line=line, controller=c, scan=scan, profile=PROFILE)


def _backend(dev=None, **kw):
    b = DeviceBackend(dev or FakeDevice(), name="fake", **kw)
    b.open()
    return b


FRAME = FrameSpec(frame_id=1, scan_size_um=2.4, pixels=16, seed=0, sample_rate_hz=FS)


def test_calibrates_dc_gain_on_the_device_and_caches_it():
    b = _backend()
    dev = b.device
    b.run_line(_cmd(FRAME, 0))
    # §4.2: ramp to 0 V, loop open, two periods of a 5 Hz triangle of the scan size
    assert dev.calls[0][0] == "ramp" and dev.calls[1] == ("configure", None, False)
    cal = dev.blocks()[:2]
    n = int(FS / 5.0)
    for _, x_ref, u, _y in cal:
        assert len(u) == n and not x_ref.any()
        assert np.ptp(u) * K0 == pytest.approx(2.4, rel=1e-9)  # u = x_d / k0
    assert u[0] == 0 and u[1] > 0  # starts at the centre, rising
    # the linear fake's ratio is exactly K_TRUE: the same moving average shaves x and u alike
    k = next(iter(b.runner.dc_gains.values()))
    assert k == pytest.approx(K_TRUE, rel=1e-9)
    n_blocks = len(dev.blocks())
    b.run_line(_cmd(FRAME, 1))  # cached: one more block, no calibration
    assert len(dev.blocks()) == n_blocks + 1 and b.runner.calibrations == 1
    other = FrameSpec(frame_id=2, scan_size_um=1.2, pixels=16, seed=0, sample_rate_hz=FS)
    b.run_line(_cmd(other, 0))  # a new size: calibrated again
    assert b.runner.calibrations == 2


@pytest.mark.parametrize("mode", ["dc", "fb", "inv"])
def test_sends_exactly_the_planners_drive_per_mode(mode):
    b = _backend()
    d = b.run_line(_cmd(FRAME, 3, mode=mode))
    raster = LinePlanner(FS).raster(2.4, 50.0, 16)
    plan = LinePlanner(FS).plan(
        model=PROFILE.g_position,
        reference_scale=PROFILE.reference_scale,
        mode=mode,
        weights=paper_controller().weights(),
        scan=raster,
        k_dc_um_per_v=K_TRUE,
    )
    _, x_ref, u_ff, y = b.device.blocks()[-1]
    np.testing.assert_allclose(x_ref, plan.x_ref_v, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(u_ff, plan.u_ff_v, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(x_ref, 0.053 * plan.x_opt_um, rtol=1e-12)  # x̂_ref = 0.053·x_opt
    if mode == "fb":
        assert not u_ff.any()  # feedback alone
    if mode == "dc":
        np.testing.assert_allclose(u_ff, plan.x_opt_um / K_TRUE, rtol=1e-9)  # Eq. 11
    # the y raster of line 3: held at the row's y on the forward half (µm / y_um_per_v)
    y_row = (-1.2 + 2.4 * 3.5 / 16) / 2.0
    n = len(x_ref)
    assert y[: n // 2] == pytest.approx(np.full(n // 2, y_row))
    # what was measured: the closed loop reaches 99 % of x_opt, open loop K_TRUE·u = x_opt
    np.testing.assert_allclose(d.x_opt_um, plan.x_opt_um, rtol=1e-9)
    e_max = 100 * np.max(np.abs(plan.x_opt_um)) / np.ptp(plan.x_opt_um)
    if mode == "dc":
        assert d.metrics["e_max_pct"] < 1e-6
    else:
        assert d.metrics["e_max_pct"] == pytest.approx((1 - TRACK) * e_max, rel=1e-6)
    assert set(d.metrics) == METRIC_KEYS and d.metrics["metrics_on"] == "sensor"
    assert d.saturation == {**d.saturation, "samples": 1, "drive_clip": 1}


def test_image_row_is_the_forward_half_binned():
    b = _backend()
    d = b.run_line(_cmd(FRAME, 0))
    n = b.runner.last_drive.samples_per_line  # 2000 at 50 Hz
    assert n == 2000
    # deflection = sample index; the forward 1000 samples in 16 bins of 62 or 63 samples
    edges = [(j * 1000 + 15) // 16 for j in range(17)]  # first index of each bin
    want = [(edges[j] + edges[j + 1] - 1) / 2 for j in range(16)]
    assert d.deflection == pytest.approx(want)
    assert d.deflection.shape == (16,)


def test_configures_only_when_the_controller_or_the_loop_changes():
    b = _backend()
    dev = b.device
    b.run_line(_cmd(FRAME, 0, mode="fb"))
    n0 = len(dev.configures())  # calibration (open) + the line's (closed)
    assert n0 == 2 and dev.configures()[-1][2] is True
    b.run_line(_cmd(FRAME, 1, mode="inv"))  # the same controller, loop still closed
    b.run_line(_cmd(FRAME, 2, mode="inv", rate=40.0))  # a rate change is not a configure
    assert len(dev.configures()) == n0
    b.run_line(_cmd(FRAME, 3, mode="dc"))  # the loop opens
    assert len(dev.configures()) == n0 + 1 and dev.configures()[-1][2] is False
    b.run_line(_cmd(FRAME, 4, mode="inv", kc=0.5))  # a new K_C
    assert len(dev.configures()) == n0 + 2 and dev.configures()[-1][1].kc == 0.5
    b.run_line(_cmd(FRAME, 5, mode="inv", kc=0.5))
    assert len(dev.configures()) == n0 + 2


def test_settles_before_the_first_imaged_line_of_a_frame():
    b = _backend(settle_lines=3)
    dev = b.device
    b.run_line(_cmd(FRAME, 0))
    blocks = dev.blocks()
    # 2 calibration blocks, the preroll move, 3 settle lines, the imaged line
    assert len(blocks) == 2 + 1 + 3 + 1
    plan = b.runner.last_drive
    move = blocks[2]
    assert len(move[1]) == round(0.02 * FS) and move[1][-1] == pytest.approx(plan.x_ref_v[0])
    for blk in blocks[3:]:
        assert np.array_equal(blk[1], plan.x_ref_v)
    b.run_line(_cmd(FRAME, 1))
    assert len(dev.blocks()) == len(blocks) + 1  # no settling within a frame


def test_generic_identification_is_one_open_loop_block_then_safe():
    b = _backend()
    u = np.sin(np.arange(500) / 10.0)
    x_hat = b.measure(u, FS)
    np.testing.assert_allclose(x_hat, K_TRUE * u / 20.0)
    assert b.device.calls[-3] == ("configure", None, False)
    assert b.device.calls[-1][0] == "ramp"


# --- link loss through the service ----------------------------------------------------------
class FakeLinkDevice(FakeDevice):
    """The fake with a link: ``drop`` raises LinkLost on the next block (optionally with the
    link staying up, a glitch), ``reconnect`` brings it back and notifies."""

    def __init__(self) -> None:
        super().__init__()
        self.up = True
        self.link_epoch = 1
        self.notify = None
        self._drop: tuple | None = None
        self.dropped = threading.Event()

    def open(self) -> None:  # the LinkedDevice contract
        self.up = True

    def close(self) -> None:
        self.up = False

    def connected(self) -> bool:
        return self.up

    def drop(self, stay_up: bool) -> None:
        self._drop = (stay_up,)

    def reconnect(self) -> None:
        self.up = True
        self.link_epoch += 1
        self.notify(True, "connected")

    def run_block(self, x_ref_v, u_ff_v, y_v):
        if self._drop is not None:
            (stay_up,), self._drop = self._drop, None
            self.up = stay_up
            self.dropped.set()
            raise LinkLost("cable glitch")  # no "link lost" in the text: classified by type
        return super().run_block(x_ref_v, u_ff_v, y_v)


def _wait(pred, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


def test_link_loss_faults_the_scan_and_it_resumes_after_reconnect(tmp_path):
    dev = FakeLinkDevice()
    backend = DeviceBackend(dev, name="fake-link")
    with TestClient(make_app(tmp_path, backend=backend)) as c:
        scanner = c.app.state.scanner
        assert dev.notify is not None  # the service hooked the device's link
        c.put(API + "/scan", json={"scan_rate_hz": 50, "pixels": 16})
        assert c.post(API + "/scan/start").status_code == 200
        assert _wait(lambda: scanner.lines_total > 3)
        # 1. the link goes down mid-scan: a fault, recorded as a link loss, no resume yet
        dev.drop(stay_up=False)
        assert _wait(lambda: scanner.state == "fault")
        st = c.get(API + "/scan").json()
        assert st["fault"] == "cable glitch" and st["connected"] is False
        assert scanner._lost_link is True and scanner.resumes == 0
        cals = backend.runner.calibrations
        # 2. it comes back: the scan resumes by itself, calibrated and configured afresh
        dev.reconnect()
        assert _wait(lambda: scanner.state == "running" and scanner.resumes == 1)
        n = scanner.lines_total
        assert _wait(lambda: scanner.lines_total > n + 3)
        assert backend.runner.calibrations == cals + 1  # a reconnect forgets the calibration
        # 3. a LinkLost while the link is already back (a glitch): still a link loss, so the
        # service resumes at once — classified by the exception's type, not by its text
        dev.drop(stay_up=True)
        assert _wait(lambda: scanner.resumes == 2 and scanner.state == "running")
        c.post(API + "/scan/stop")


# --- the twin ---------------------------------------------------------------------------------
def test_twin_through_device_backend_matches_twin_scanner_at_150_hz_inv():
    """Same profile, same settle time, same line rate, mode "inv"; only the noise streams
    differ (one twin for the backend's life vs TwinScanner's per-seed twin) and the DC gain
    is calibrated on the sensor's reading (the runner's one calibration), checked against the
    true position of a fresh twin. Tolerance: the per-line e_max scatters by ≈ 0.15 %-points from line to line (sensor
    noise and ADC at the error peak), so the frame means are compared within 4 standard
    errors of their difference, estimated from the lines themselves; k within 0.5 %."""
    from afmcore.twin.scanner import TwinScanner
    from server.scanner.sim import twin_backend

    b = twin_backend()
    b.open()
    prof = b.device.profile
    frame = FrameSpec(frame_id=1, scan_size_um=2.4, pixels=32, seed=1, sample_rate_hz=FS)
    c = paper_controller()
    scan = ScanSettings(scan_rate_hz=150, scan_size_um=2.4, pixels=32, seed=1)
    ours = []
    for i in range(32):
        d = b.run_line(LineCommand(frame, i, c, scan, prof.scanner))
        ours.append(d.metrics["e_max_pct"])
    assert d.metrics["metrics_on"] == "sensor"
    assert 0 < b.frame_info()["distortion"]["correlation"] <= 1
    ts = TwinScanner(
        prof, mode="inv", scan_size_um=2.4, scan_rate_hz=150, pixels=32, seed=1, settle_s=0.05
    )
    theirs = [lr.e_max_pct for lr in ts.scan_frame()]
    a, t = np.array(ours), np.array(theirs)
    se = math.sqrt(a.var(ddof=1) / a.size + t.var(ddof=1) / t.size)
    print(
        f"\ne_max: DeviceBackend {a.mean():.3f} ± {a.std():.3f} %, TwinScanner "
        f"{t.mean():.3f} ± {t.std():.3f} %, |Δ| {abs(a.mean() - t.mean()):.3f} (4 SE {4 * se:.3f})"
    )
    assert abs(a.mean() - t.mean()) <= 4 * se
    assert 0.5 < a.mean() < 5  # inversion at 150 Hz stays small (the paper: ≈ 2 %)
    k = next(iter(b.runner.dc_gains.values()))
    assert k == pytest.approx(_true_dc_gain(prof, 2.4), rel=5e-3)


def _true_dc_gain(prof, size_um: float) -> float:
    """The independent reference for §4.2's k: the TRUE position over the APPLIED drive
    (the runner uses the sensor over the commanded drive) on a fresh twin, second period of
    the 5 Hz triangle."""
    from afmcore.trajectory import triangle_wave
    from afmcore.twin.device import TwinDevice

    k0 = prof.scanner.g_position.dc_gain()
    n = int(round(prof.sample_rate_hz / prof.calibration_rate_hz))
    u = np.roll(triangle_wave(n, size_um), -(n // 4)) / k0
    dev = TwinDevice(prof, np.random.default_rng(0))
    dev.configure(None, False)
    dev.run_lines(np.zeros(n), u, np.zeros(1), image_samples=0)
    ln = dev.run_lines(np.zeros(n), u, np.zeros(1), image_samples=0)
    return float(np.ptp(ln.x_true_um[0]) / np.ptp(ln.u_v[0]))


# --- no second copy of the equations ------------------------------------------------------------
def test_server_scanner_never_applies_the_equations_itself():
    root = Path(__file__).resolve().parents[1] / "server" / "scanner"
    pat = re.compile(r"\b(optimal_inverse|mode_feedforward|tracking_metrics)\s*\(")
    hits = [
        f"{p.name}:{i}"
        for p in sorted(root.glob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pat.search(line)
    ]
    assert not hits, hits
    assert len(list(root.glob("*.py"))) >= 6  # the directory really was searched


def test_sim_without_the_twin_fails_loudly(monkeypatch):
    import server.scanner.sim as sim
    from server.app import make_backend
    from server.settings import ServerSettings

    monkeypatch.setattr(sim, "twin_import_error", lambda: "ImportError: no numba")
    with pytest.raises(RuntimeError, match="digital twin cannot be loaded.*no numba"):
        make_backend(ServerSettings(scanner="sim"))


def test_the_same_settings_objects_are_derived_once_and_new_ones_again():
    """The live state hands the same (immutable) controller and profile objects to every
    line until a change: the model, weights and design are derived once for them, so the
    runner's identity caches hold (the same drive object line after line); a new
    controller object with other inversion weights gives a new drive."""
    b = _backend()
    cmd = _cmd(FRAME, 0)
    b.run_line(cmd)
    drive = b.runner.last_drive
    for line in (1, 2, 3):
        b.run_line(dataclasses.replace(cmd, line=line))
        assert b.runner.last_drive is drive
    inv = cmd.controller.inversion.model_copy(update={"cutoff_hz": 300.0})  # 650 Hz before
    other = cmd.controller.model_copy(update={"inversion": inv})
    b.run_line(dataclasses.replace(cmd, line=4, controller=other))
    assert b.runner.last_drive is not drive
    assert b.last_weights == other.weights() != cmd.controller.weights()
    assert not np.allclose(b.runner.last_drive.u_ff_v, drive.u_ff_v)

"""The dashboard's GUI, built without a server: every control explains itself."""

from __future__ import annotations

import re

import pytest

from frontend.testing import free_port

UNIT = re.compile(r"\((?:[^()]*)\)|\(log₁₀\)")


@pytest.fixture(scope="module")
def dash():
    from frontend.app import Dashboard

    d = Dashboard("http://127.0.0.1:9", port=free_port())  # nothing listens: no start()
    yield d
    d.stop()


def _inputs(dash):
    """Every labelled control (inputs and buttons; the progress bar has no label)."""
    handles = dash.server.gui._gui_input_handle_from_uuid.values()
    return [h for h in handles if hasattr(h, "label")]


def test_every_control_has_a_hint(dash):
    missing = [h.label for h in _inputs(dash) if not (getattr(h, "hint", None) or "").strip()]
    assert not missing, f"controls without a hint: {missing}"


def test_every_numeric_control_has_units(dash):
    from viser import GuiNumberHandle, GuiSliderHandle

    numeric = [h for h in _inputs(dash) if isinstance(h, GuiNumberHandle | GuiSliderHandle)]
    assert len(numeric) >= 25
    missing = [h.label for h in numeric if not UNIT.search(h.label)]
    assert not missing, f"numeric controls without units in the label: {missing}"


def test_default_view_has_kc_first_and_the_readout(dash):
    labels = [h.label for h in _inputs(dash)]
    assert labels[0].startswith("K_C")  # above the tabs, always in view
    assert "Gain margin" in dash.feedback.readout.content
    assert [p.title for p in dash.panels] == [
        "Model", "Feedback", "Feedforward", "Scan", "Image", "Z axis", "Runs", "Paper & export",
        "Auto-tune", "Guide", "Control",
    ]  # fmt: skip


def test_suggest_a_safe_design_reaches_the_autotune_panel(dash, monkeypatch):
    from frontend.viser_ext import fire_as_client

    asked = []
    monkeypatch.setattr(dash.autotune, "suggest_safe_design", asked.append)
    fire_as_client(dash.feedback.suggest, True, client=object())
    dash.pool.submit(lambda: None).result()
    for _ in range(200):  # the pool runs the request on a worker
        if asked:
            break
        dash.pool.submit(lambda: None).result()
    assert asked == [None]  # no refusal yet: the panel asks with the form's margins
    assert dash.autotune in dash.panels


def test_a_scan_started_before_the_stream_connected_is_shown_running(dash):
    """Starting a scan changes no state version, so a scan started between the boot load
    and the stream's connection is told only by the connection's snapshot: the dashboard
    takes the scan state from it even when it skips the reload (seen: "scanner idle" while
    the twin ran)."""
    import time

    from server.schemas.stream import SnapshotMessage

    dash.scan_status = {"state": "idle"}
    dash._last_load = time.monotonic()  # just loaded: the snapshot's reload is skipped
    dash.controller.version = 7
    scan = {
        "scan_rate_hz": 150.0, "scan_size_um": 2.4, "pixels": 256, "seed": 0,
        "state": "running", "sample_rate_hz": 1e5, "speed_factor": 1.0, "backend": "twin",
    }  # fmt: skip
    msg = SnapshotMessage(
        state_version=7,
        controller={},
        scan=scan,
        model={"profile": {}, "source": "paper", "version": 0},
        safety={"safe": True, "stable": True},
    )
    dash._on_stream(msg)
    assert dash.scan_status["state"] == "running"
    assert "scanner <b>running</b>" in dash.conn.content

"""bench/ui_stages.py's stage table: each K_C change is followed from the page's click to
its drawn chart through the dashboard's stamps, in order, and a change whose stamps are
missing is left out (not matched to another change's). No timing is measured here."""

from __future__ import annotations

import pytest

ui_stages = pytest.importorskip("bench.ui_stages")


def _change(click_ms: float, recv_after: float, drawn_after: float) -> dict:
    """A page record as ui_latency's ARM_JS resolves it (page clock: origin 1000 ms)."""
    t_key = 50.0 + click_ms
    return {
        "tKey": t_key,
        "epochKey": 1000.0 + t_key,
        "tRecv": t_key + recv_after,
        "tPlot": t_key + drawn_after,
    }


def test_timeline_joins_page_and_dashboard_stamps(monkeypatch):
    # two changes, clicked at Unix 1100 and 1600 ms (page times 100 and 600 + origin 1000)
    details = [_change(50.0, 60.0, 75.0), _change(550.0, 40.0, 50.0)]
    stamps = {
        "callback": [1110.0, 1605.0],
        "write_done": [1130.0, 1620.0],
        "queued": [1140.0, 1625.0],
        "sent": [1145.0, 1630.0],
    }
    monkeypatch.setattr(ui_stages, "STAMPS", stamps)
    t = ui_stages.timeline(details)
    assert t["changes_followed"] == 2
    assert t["click → slider callback"]["p50_ms"] == pytest.approx((10 + 5) / 2)
    assert t["callback → write answered"]["max_ms"] == pytest.approx(20.0)
    # sent → received: 1160 − 1145 = 15 and 1640 − 1630 = 10
    assert t["sent → received by the page"]["max_ms"] == pytest.approx(15.0)
    assert t["click → chart drawn (total)"]["max_ms"] == pytest.approx(75.0)


def test_a_change_without_its_stamps_is_left_out(monkeypatch):
    details = [_change(50.0, 60.0, 75.0), _change(550.0, 40.0, 50.0)]
    # the second change's write never answered: only the first change is followed, and the
    # first change's stamps are not reused for the second
    stamps = {
        "callback": [1110.0, 1605.0],
        "write_done": [1130.0],
        "queued": [1140.0],
        "sent": [1145.0],
    }
    monkeypatch.setattr(ui_stages, "STAMPS", stamps)
    t = ui_stages.timeline(details)
    assert t["changes_followed"] == 1 and t["changes"] == 2
    assert t["click → chart drawn (total)"]["n"] == 1

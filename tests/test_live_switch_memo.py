"""A controller write made mid-scan checks its switch transient (``server.safety.
switch_reason``); :class:`server.live.SwitchCache` keeps each switch's answer, so a slider
moved back and forth between two values does not simulate the same switch again. The
answer must be the one a new computation gives, a refusal must stay a refusal, and a
model or limits change must not be answered from the old cache."""

from __future__ import annotations

import dataclasses

import pytest

import server.live as live_mod
from afmcore.twin import switch as sw
from server.errors import Refused
from server.live import Live
from server.safety import SafetyLimits, switch_reason
from server.schemas.controller import paper_controller

REFUSAL = {"code": "switch_transient", "field": None, "message": "m", "hint": "h"}


def _counting(monkeypatch, fn):
    calls = []

    def counted(*a):
        calls.append(a)
        return fn(*a)

    monkeypatch.setattr(live_mod, "switch_reason", counted)
    return calls


@pytest.fixture
def live():
    lv = Live(SafetyLimits())
    lv.scanning = lambda: True
    return lv


def test_a_switch_checked_before_is_not_simulated_again(live, monkeypatch):
    calls = _counting(monkeypatch, switch_reason)
    a = live.controller.model_copy(update={"kc": 0.5012})
    b = live.controller.model_copy(update={"kc": 0.7943})
    live.apply(controller=a)  # paper → a
    live.apply(controller=b)  # a → b
    live.apply(controller=a)  # b → a
    assert len(calls) == 3
    live.apply(controller=b)  # a → b again: kept
    live.apply(controller=a)  # b → a again: kept
    assert len(calls) == 3
    assert live.controller == a
    # what was kept is what the check computes from scratch (nothing of afmcore kept)
    sw.clear_caches()
    for old, new in ((a, b), (b, a)):
        key = (0, old.model_dump_json(), new.model_dump_json(), 2.4, 30.0, 256, 10.0, 1e5)
        assert live._switches.get_or_compute(key, lambda: pytest.fail("not kept")) == (
            switch_reason(live.profile, old, new, live.scan, live.limits)
        )


def test_a_refused_switch_stays_refused_and_changes_nothing(live, monkeypatch):
    calls = _counting(monkeypatch, lambda *a: dict(REFUSAL))
    new = live.controller.model_copy(update={"kc": 0.6})
    before = live.snapshot()
    for _ in range(2):
        with pytest.raises(Refused) as exc:
            live.apply(controller=new)
        assert "switch_transient" in str(exc.value.body)
        assert live.snapshot() is before
    assert len(calls) == 1  # the second refusal came from the cache...
    # ...as a copy: a caller that edits its reason does not edit the kept one
    key = next(iter(live._switches._lru))
    got = live._switches.get_or_compute(key, lambda: None)
    got["message"] = "edited"
    assert live._switches.get_or_compute(key, lambda: None)["message"] == "m"


def test_a_model_or_limits_change_checks_the_switch_again(live, monkeypatch):
    calls = _counting(monkeypatch, lambda *a: None)
    a = live.controller.model_copy(update={"kc": 0.5012})
    b = live.controller.model_copy(update={"kc": 0.7943})
    live.apply(controller=a)
    live.apply(controller=b)
    assert len(calls) == 2
    stiffer = dataclasses.replace(live.profile, sensor_um_per_v=live.profile.sensor_um_per_v * 1.1)
    live.apply(profile=stiffer, profile_source="test")
    live.apply(controller=a)  # b → a on the new model: checked
    assert len(calls) == 3 and calls[-1][0] is stiffer
    live.apply(controller=b)  # a → b: checked on the new model
    assert len(calls) == 4
    live.set_limits(dataclasses.replace(live.limits, amp_limit_v=9.0))
    live.apply(controller=a)  # b → a under new limits: checked
    assert len(calls) == 5 and calls[-1][4].amp_limit_v == 9.0


def test_an_idle_scanner_does_not_check_the_switch(monkeypatch):
    calls = _counting(monkeypatch, lambda *a: dict(REFUSAL))
    lv = Live(SafetyLimits())
    lv.scanning = lambda: False
    new = paper_controller().model_copy(update={"kc": 0.6})
    lv.apply(controller=new)
    assert lv.controller == new and calls == []


def test_a_change_the_gate_refuses_is_refused_for_the_gate_reasons_alone(live, monkeypatch):
    calls = _counting(monkeypatch, lambda *a: dict(REFUSAL))
    with pytest.raises(Refused) as exc:  # unstable: the gate refuses, no switch is checked
        live.apply(controller=live.controller.model_copy(update={"kc": 50.0}))
    codes = [r["code"] for r in exc.value.body["reasons"]]
    assert "unstable" in codes and "switch_transient" not in codes
    assert calls == []

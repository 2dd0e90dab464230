"""The helpers the dashboard's panels and images now share: :meth:`Panel.attempt` (call the
API or toast why not) and the scale-bar pieces in :mod:`afmcore.colormap`."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from afmcore.colormap import length_text, nice_length_um
from frontend.client import ApiError
from frontend.panels.base import Panel


class _Toasts:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def notify(self, title, body, *, color=None, client=None, client_id=None):
        self.calls.append((title, body, color, client, client_id))


@pytest.fixture()
def panel():
    toasts = _Toasts()
    app = SimpleNamespace(server=SimpleNamespace(gui=None), api=None, toasts=toasts)
    app.notify = toasts.notify
    return Panel(app)


REFUSAL = ApiError(
    409,
    {"detail": {"message": "K_C unsafe", "reasons": [{"message": "gm low", "hint": "lower K_C"}]}},
)


def test_attempt_returns_the_value_and_toasts_nothing(panel):
    assert panel.attempt(lambda: {"state": "running"}, "Cannot start") == (
        True,
        {"state": "running"},
    )
    assert panel.app.toasts.calls == []


@pytest.mark.parametrize(
    ("kw", "title", "body"),
    [
        ({}, "Cannot start (409)", "K_C unsafe; gm low"),
        ({"hints": True}, "Cannot start (409)", "K_C unsafe; gm low Next step: lower K_C."),
        ({"refused": "Start refused"}, "Start refused (409)", "K_C unsafe; gm low"),
    ],
)
def test_attempt_toasts_an_api_refusal_to_the_asking_browser(panel, kw, title, body):
    def refuse():
        raise REFUSAL

    assert panel.attempt(refuse, "Cannot start", client_id=7, **kw) == (False, None)
    assert panel.app.toasts.calls == [(title, body, "red", None, 7)]


def test_attempt_toasts_any_other_error_with_the_failed_title(panel):
    def unreachable():
        raise ConnectionError("connection refused")

    client = object()
    out = panel.attempt(unreachable, "Export failed", refused="Export refused", client=client)
    assert out == (False, None)
    assert panel.app.toasts.calls == [("Export failed", "connection refused", "red", client, None)]


@pytest.mark.parametrize(
    ("size_um", "slack", "bar_um"),
    [
        (2.4, 1.0, 0.5),  # a quarter is 0.6: 0.5 is the largest 1-2-5 length not above
        (2.4, 1.5, 0.5),  # up to 0.9: still 0.5
        (32.0, 1.0, 5.0),  # a quarter is 8
        (32.0, 1.5, 10.0),  # up to 12: the dashboard's bar is 10 µm
        (40.0, 1.0, 10.0),  # exactly a quarter
        (0.3, 1.5, 0.1),  # up to 0.1125
    ],
)
def test_nice_length_um_by_hand(size_um, slack, bar_um):
    assert nice_length_um(size_um, slack=slack) == pytest.approx(bar_um, rel=1e-12)


@pytest.mark.parametrize(("um", "text"), [(0.5, "500 nm"), (2.0, "2 µm"), (1.0, "1 µm")])
def test_length_text(um, text):
    assert length_text(um) == text

"""What every panel shares: a handle on the dashboard, event hooks and a render tick."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from frontend.app import Dashboard

log = logging.getLogger("frontend.panels")


class Panel:
    """One tab of the dashboard. Subclasses build their GUI in :meth:`build`.

    Hooks (all called on worker threads, never on viser's event loop):

    * :meth:`on_event(kind, payload)` — "model", "scan", "scan_settings", "frame", "runs",
      "connection", "initial";
    * :meth:`on_controller(ev)` — a :class:`frontend.state.ControllerEvent`;
    * :meth:`tick(now)` — ≈ 20 times a second, to push live data to the GUI.
    """

    title = "Panel"
    icon: Any = None

    def __init__(self, app: Dashboard) -> None:
        self.app = app
        self.server = app.server
        self.gui = app.server.gui
        self.api = app.api

    @property
    def shown(self) -> bool:
        """True while this panel's section is the one the dashboard shows."""
        return getattr(self.app, "shown_section", self.title) == self.title

    def build(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def on_event(self, kind: str, payload: Any) -> None:
        pass

    def on_controller(self, ev) -> None:
        pass

    def on_client_connect(self, client) -> None:
        pass

    def tick(self, now: float) -> None:
        pass


def user_event(event) -> bool:
    """True when a GUI callback comes from a browser, False when we set the value."""
    return getattr(event, "client", None) is not None


def client_id(event) -> int | None:
    return getattr(event, "client_id", None)

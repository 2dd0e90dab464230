"""What every panel shares: a handle on the dashboard, event hooks and a render tick."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from frontend.client import ApiError
from frontend.client_extra import with_hints

if TYPE_CHECKING:
    from frontend.app import Dashboard

log = logging.getLogger("frontend.panels")


class Panel:
    """One section of the dashboard. Subclasses build their GUI in :meth:`build`.

    Hooks (all called on worker threads, never on viser's event loop):

    * :meth:`on_event(kind, payload)` — "model", "scan", "scan_settings", "frame", "runs",
      "connection", "initial";
    * :meth:`on_controller(ev)` — a :class:`frontend.state.ControllerEvent`;
    * :meth:`tick(now)` — ≈ 20 times a second, to push live data to the GUI.
    """

    title = "Panel"
    icon: Any = None
    #: tick (live updates) even while another section is shown (e.g. the 3-D surface,
    #: which is in the scene whatever the section)
    tick_when_hidden = False

    def __init__(self, app: Dashboard) -> None:
        self.app = app
        self.server = app.server
        self.gui = app.server.gui
        self.api = app.api

    def coalesced(self, fn: Callable[[], Any], name: str):
        """A :class:`frontend.coalesce.Coalescer` that runs ``fn()`` on the dashboard's pool,
        one call at a time, once more after the submits that came while it ran. For
        refreshes that an event triggers (a completed frame: up to tens a second at a fast
        line rate and a small image): one task each would queue on the pool faster than
        they finish, and every click behind them (an export) would wait longer and longer.
        ``fn`` is looked up on each call (``getattr(self, fn.__name__)``)."""
        from frontend.coalesce import Coalescer

        attr = fn.__name__
        return Coalescer(lambda _value: getattr(self, attr)(), executor=self.app.pool, name=name)

    @property
    def shown(self) -> bool:
        """True while this panel's section is the one the dashboard shows."""
        return self.app.shown_section == self.title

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

    def attempt(
        self,
        call: Callable[[], Any],
        failed: str,
        *,
        refused: str | None = None,
        hints: bool = False,
        client=None,
        client_id: int | None = None,
    ) -> tuple[bool, Any]:
        """``(True, call())``, or ``(False, None)`` after a red toast to the browser that
        asked: "<refused> (<HTTP status>)" with the API's message for an API error (plus
        the refusal's next steps with ``hints``), "<failed>" with the error otherwise."""
        try:
            return True, call()
        except ApiError as exc:
            body = with_hints(exc.message, exc) if hints else exc.message
            title = f"{refused or failed} ({exc.status})"
            self.app.notify(title, body, color="red", client=client, client_id=client_id)
        except Exception as exc:
            self.app.notify(failed, str(exc), color="red", client=client, client_id=client_id)
        return False, None


def user_event(event) -> bool:
    """True when a GUI callback comes from a browser, False when we set the value."""
    return event.client is not None


def client_id(event) -> int | None:
    """The id of the browser a GUI callback comes from (None when we set the value)."""
    return event.client_id

"""Shared module fixtures of the browser tests (tests/test_browser_*.py).

``stack`` (one API + dashboard; speed factor from the module's ``STACK_SPEED_FACTOR``,
default 4), ``browser`` (one headless Chromium) and ``page`` (a dashboard page, live once
the readout shows a margin) are module-scoped; a module may override any of them. Without
Chromium they skip, unless ``CI`` is set (:func:`frontend.testing.require_browser`).
"""

from __future__ import annotations

import pytest

from frontend.testing import ARTIFACTS_DIR, browser_stack, chromium, open_dashboard


@pytest.fixture(scope="module")
def stack(request):
    with browser_stack(getattr(request.module, "STACK_SPEED_FACTOR", 4.0), ARTIFACTS_DIR) as s:
        yield s


@pytest.fixture(scope="module")
def browser(stack):
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def page(browser, stack):
    pg = open_dashboard(browser, stack.ui_url)
    yield pg
    pg.close()

"""The test process's one Chromium (frontend.testing.SharedChromium): each lease opens
contexts of its own and closes them at its end, and between leases ``asyncio.run`` works
(Playwright's sync API marks its loop as running while it is in use)."""

from __future__ import annotations

import asyncio

import pytest

from frontend.testing import _shared_chromium, chromium, require_browser

pytestmark = pytest.mark.browser


async def _answer() -> int:
    await asyncio.sleep(0)
    return 42


def test_leases_share_one_chromium_with_separate_contexts_and_asyncio_runs_between():
    require_browser()
    with chromium() as first:
        browser = first._browser
        n_contexts = len(browser.contexts)
        page = first.new_page()
        page.context.add_cookies([{"name": "k", "value": "v", "url": "http://127.0.0.1/"}])
        first.new_context()
        assert len(browser.contexts) == n_contexts + 2
        pending = _answer()
        with pytest.raises(RuntimeError):  # during a lease the loop is marked running
            asyncio.run(pending)
        pending.close()
    assert asyncio.run(_answer()) == 42  # between leases it is not
    with chromium() as second:
        assert second._browser is browser  # the same Chromium, not a second launch
        assert page.is_closed()  # the first lease's contexts went with it
        assert len(browser.contexts) == n_contexts
        fresh = second.new_page()
        assert fresh.context.cookies() == []  # nothing of the first lease's context
        assert fresh.evaluate("() => 1 + 1") == 2
    assert _shared_chromium() is not None
    assert asyncio.run(_answer()) == 42

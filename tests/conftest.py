"""Shared module fixtures of the browser tests (tests/test_browser_*.py).

``stack`` (one API + dashboard; speed factor from the module's ``STACK_SPEED_FACTOR``,
default 4), ``browser`` (one headless Chromium) and ``page`` (a dashboard page 1400 px wide
and ``PAGE_HEIGHT_PX`` high, default 900, live once the readout shows a margin) are
module-scoped; a module may override any of them. Without Chromium they skip, unless ``CI``
is set (:func:`frontend.testing.require_browser`).

Each module's stack is its own: fresh ``afmtune serve`` and ``afmtune ui`` processes on a
fresh data dir, so no module sees another's state. They are forked from one fork server per
test process (:mod:`frontend.stack_forkserver`), which has done the imports once (≈ 2.5
CPU-s saved per stack); ``AFMTUNE_TEST_FORK=0`` starts them as plain subprocesses instead.
"""

from __future__ import annotations

import os

# one BLAS/OpenMP thread (as ``afmtune`` sets for itself): two xdist workers on two cores
# with a BLAS pool each spin against each other; set before the workers import NumPy
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402

from frontend.testing import ARTIFACTS_DIR, browser_stack, chromium, open_dashboard  # noqa: E402


@pytest.fixture(scope="module")
def stack(request):
    with browser_stack(getattr(request.module, "STACK_SPEED_FACTOR", 4.0), ARTIFACTS_DIR) as s:
        yield s


@pytest.fixture(scope="module")
def browser(stack):
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def page(request, browser, stack):
    pg = open_dashboard(browser, stack.ui_url)
    height_px = getattr(request.module, "PAGE_HEIGHT_PX", None)
    if height_px is not None:
        pg.set_viewport_size({"width": 1400, "height": height_px})
    yield pg
    pg.close()


@pytest.fixture(scope="session")
def auth_stack():
    """An API + dashboard with a users file and AFM_API_TOKEN (:mod:`tests.auth_stack`),
    shared by the users, roles, rebinding and login tests."""
    from tests.auth_stack import auth_stack as start

    with start() as s:
        yield s

"""Shared module fixtures of the browser tests (tests/test_browser_*.py).

``stack`` (one API + dashboard; speed factor from the module's ``STACK_SPEED_FACTOR``,
default 4), ``browser`` (headless Chromium) and ``page`` (a dashboard page 1400 px wide
and ``PAGE_HEIGHT_PX`` high, default 900, live once the readout shows a margin) are
module-scoped; a module may override any of them. Without Chromium they skip, unless ``CI``
is set (:func:`frontend.testing.require_browser`).

Chromium itself is launched once per test process (xdist worker) and lent to each module
in turn (:class:`frontend.testing.SharedChromium`, closed at the session's end): a module's
``browser`` opens its pages in contexts of its own and closes them when the module ends,
so no module sees another's cookies, storage or routes. ``AFMTUNE_TEST_SHARED_BROWSER=0``
gives each module a Chromium of its own again.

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


def _share_httpx_default_tls_context() -> None:
    """``httpx.get``/``post``/… open a client per call, and each client builds a fresh TLS
    context (the CA bundle parsed again: ≈ 35 ms of CPU, even for the http:// URLs every
    test uses) — CPU taken from the servers under test on a two-core host. The default
    context (verify=True, no client cert) is the same every time: build it once per test
    process and lend it to every client (an ``ssl.SSLContext`` may be shared). Any other
    ``verify``/``cert`` builds its own as before; an httpx without this hook is left alone."""
    try:
        from httpx._transports import default as transports
    except ImportError:
        return
    build = getattr(transports, "create_ssl_context", None)
    if build is None or getattr(build, "_afmtune_shared", False):
        return
    shared: dict[bool, object] = {}  # by trust_env (SSL_CERT_FILE/DIR are read then)

    def create_ssl_context(verify=True, cert=None, trust_env=True):
        if verify is not True or cert is not None:
            return build(verify=verify, cert=cert, trust_env=trust_env)
        key = bool(trust_env)
        if key not in shared:
            shared[key] = build(verify=True, cert=None, trust_env=trust_env)
        return shared[key]

    create_ssl_context._afmtune_shared = True
    transports.create_ssl_context = create_ssl_context


_share_httpx_default_tls_context()

from frontend.testing import (  # noqa: E402
    ARTIFACTS_DIR,
    browser_stack,
    chromium,
    close_shared_chromium,
    open_dashboard,
)


def pytest_sessionfinish(session, exitstatus):
    """Close this process's shared Chromium (:func:`frontend.testing.chromium`), if any."""
    close_shared_chromium()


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


def pytest_configure(config):
    """With xdist: the modules longest first (:class:`tests.schedule.LongestFirstPlugin`)."""
    if config.pluginmanager.hasplugin("xdist"):
        from tests.schedule import LongestFirstPlugin

        config.pluginmanager.register(LongestFirstPlugin(), "afmtune-longest-first")

"""Helpers for the browser tests and the latency benchmark: start the real API
(``afmtune serve --no-ui``) and the dashboard (``afmtune ui``) as subprocesses on free
ports, launch Debian's Chromium through Playwright, and drive viser's controls.

Only subprocesses and HTTP: nothing here imports the server.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from frontend.viser_ext import MessageLog, approx_bytes

__all__ = [
    "CHROMIUM",
    "CHROMIUM_FLAGS",
    "MessageLog",
    "BrowserLease",
    "SharedChromium",
    "Stack",
    "approx_bytes",
    "chromium",
    "chromium_missing_reason",
    "close_shared_chromium",
    "fork_server",
    "free_port",
    "launch_chromium",
    "start_stack",
    "wait_http",
]

CHROMIUM = "/usr/bin/chromium"
#: the checked recipe (../shared/docs/browser-testing.md): root, headless, no network chatter
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
INSTALL_HINT = (
    "Chromium is not installed at /usr/bin/chromium; install it with "
    "`apt-get update && apt-get install -y chromium` (Debian package) to run the browser tests"
)


def chromium_missing_reason() -> str | None:
    """None when Chromium and Playwright are usable, else why not (with the install hint)."""
    if not Path(CHROMIUM).exists():
        return INSTALL_HINT
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright Python package is missing: pip install playwright"
    return None


def free_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float = 30.0, proc: subprocess.Popen | None = None) -> None:
    """Poll ``url`` every 50 ms until it answers below 500 (or ``proc`` exits).

    One client for the whole wait: ``httpx.get`` builds a TLS context per call (≈ 35 ms of
    CPU, even for http://), which at this rate took ~40 % of a core from the very process
    start-up being waited for."""
    deadline = time.monotonic() + timeout
    last = None
    with httpx.Client(timeout=1.0) as client:
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(
                    f"process exited with code {proc.returncode} before {url} answered"
                )
            try:
                r = client.get(url)
                if r.status_code < 500:
                    return
            except httpx.HTTPError as exc:
                last = exc
            time.sleep(0.05)
    raise TimeoutError(f"{url} did not answer within {timeout} s ({last})")


@dataclass
class Stack:
    """A running API + dashboard pair (``stop()`` ends both)."""

    api_url: str
    ui_url: str
    data_dir: Path
    procs: list[subprocess.Popen] = field(default_factory=list)
    logs: list[Path] = field(default_factory=list)
    _tmp: tempfile.TemporaryDirectory | None = None

    def api(self, path: str) -> str:
        return f"{self.api_url}/api/v1{path}"

    def log_tail(self, n: int = 40) -> str:
        out = []
        for p in self.logs:
            try:
                lines = p.read_text(errors="replace").splitlines()[-n:]
            except OSError:
                continue
            out.append(f"--- {p.name}\n" + "\n".join(lines))
        return "\n".join(out)

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in reversed(self.procs):
            try:
                p.wait(timeout=8)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        if self._tmp is not None:
            self._tmp.cleanup()


#: ``AFMTUNE_TEST_FORK=0`` starts each stack process with a fresh interpreter (Popen)
FORK_ENV = "AFMTUNE_TEST_FORK"
_FORK_SERVERS: list = []  # at most one, for the environment it was started with


def _forkable(extra_env: dict | None) -> bool:
    """Whether a stack may come from the fork server: in a pytest run (the benches keep
    plain subprocesses, whose start-up they may measure), unless ``AFMTUNE_TEST_FORK=0``,
    and only ``AFM_*`` variables differ from the test process's environment (those are
    read when the app starts, never at import)."""
    if "pytest" not in sys.modules or os.environ.get(FORK_ENV, "1") == "0":
        return False
    return all(k.startswith("AFM_") for k in (extra_env or {}))


def _fork_server(base_env: dict[str, str]):
    """This process's fork server (:mod:`frontend.stack_forkserver`) for ``base_env``,
    started on first use and ended at exit; a new one when the environment changed; None
    (with a warning) when it cannot start."""
    import atexit

    from frontend.stack_forkserver import ForkServer

    imports_env = {k: v for k, v in base_env.items() if k != "PYTEST_CURRENT_TEST"}
    if _FORK_SERVERS and _FORK_SERVERS[0].env != imports_env:
        _FORK_SERVERS.pop().close()
    if not _FORK_SERVERS:
        try:
            server = ForkServer(imports_env)
        except (OSError, RuntimeError) as exc:  # e.g. an import failed: plain subprocesses
            import warnings

            warnings.warn(f"no fork server for the test stacks ({exc})", stacklevel=2)
            return None
        atexit.register(server.close)
        _FORK_SERVERS.append(server)
    return _FORK_SERVERS[0]


def fork_server():
    """The fork server this process's stacks come from (for the test environment)."""
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}
    return _fork_server(dict(base_env, PYTHONUNBUFFERED="1"))


def _start_afmtune(forks, py: str, env: dict[str, str], log: Path, argv: list[str]):
    """``python -m afmtune <argv>`` with ``env``, its output to ``log``: forked from
    ``forks`` (the imports done once per test process) or, when None, a fresh Popen."""
    if forks is not None:
        return forks.spawn(argv, env, str(log), os.getcwd())
    return subprocess.Popen(
        [py, "-m", "afmtune", *argv], env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT
    )


def start_stack(
    *,
    speed_factor: float = 4.0,
    token: str | None = None,
    ui: bool = True,
    extra_env: dict | None = None,
    log_dir: Path | None = None,
    prepare: Callable[[Path], None] | None = None,
) -> Stack:
    """Start ``afmtune serve --no-ui`` (temp data dir, ``speed_factor``) and ``afmtune ui``.

    ``prepare(data_dir)`` runs before the API starts (e.g. to store runs in it)."""
    tmp = tempfile.TemporaryDirectory(prefix="afmtune-e2e-")
    data_dir = Path(tmp.name) / "data"
    logs = Path(log_dir) if log_dir else Path(tmp.name)
    logs.mkdir(parents=True, exist_ok=True)
    api_port, ui_port = free_port(), free_port()
    # a developer's AFM_* must not leak in
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}
    base_env["PYTHONUNBUFFERED"] = "1"
    env = dict(base_env)
    env.update(
        {
            "AFM_SPEED_FACTOR": str(speed_factor),
            "AFM_ALLOWED_ORIGINS": f"http://127.0.0.1:{ui_port},http://localhost:{ui_port}",
            "PYTHONUNBUFFERED": "1",
        }
    )
    if token:
        env["AFM_API_TOKEN"] = token
    env.update(extra_env or {})
    py = sys.executable
    stack = Stack(
        api_url=f"http://127.0.0.1:{api_port}",
        ui_url=f"http://127.0.0.1:{ui_port}",
        data_dir=data_dir,
        _tmp=tmp,
    )
    if prepare is not None:
        data_dir.mkdir(parents=True, exist_ok=True)
        prepare(data_dir)
    api_log = logs / f"api-{api_port}.log"
    stack.logs.append(api_log)
    forks = _fork_server(base_env) if _forkable(extra_env) else None
    api_proc = _start_afmtune(
        forks, py, env, api_log,
        ["serve", "--no-ui", "--port", str(api_port), "--data-dir", str(data_dir),
         "--log-level", "warning"],
    )  # fmt: skip
    stack.procs.append(api_proc)
    try:
        wait_http(stack.api("/health"), timeout=60.0, proc=api_proc)
        if ui:
            ui_log = logs / f"ui-{ui_port}.log"
            stack.logs.append(ui_log)
            ui_proc = _start_afmtune(
                forks, py, env, ui_log, ["ui", "--api", stack.api_url, "--port", str(ui_port)]
            )
            stack.procs.append(ui_proc)
            wait_http(stack.ui_url, timeout=60.0, proc=ui_proc)
    except Exception:
        log = stack.log_tail()
        stack.stop()
        raise RuntimeError(f"could not start the stack:\n{log}") from None
    return stack


def launch_chromium(playwright, headless: bool = True):
    return playwright.chromium.launch(
        executable_path=CHROMIUM, args=list(CHROMIUM_FLAGS), headless=headless
    )


# --- the browser tests' module fixtures ----------------------------------------------------

#: where the browser tests put screenshots and the stack's logs
ARTIFACTS_DIR = Path(__file__).resolve().parents[1] / "test-artifacts"

#: JS: true once the dashboard's loop readout shows a gain margin (the page is live)
READOUT_READY_JS = (
    "() => { const e = document.getElementById('afm-readout'); return e && e.dataset.gm !== '—'; }"
)


def require_browser() -> None:
    """Skip the calling test without Chromium/Playwright (with the install hint), fail
    instead when ``CI`` is set (a CI box must run the browser tests)."""
    import pytest

    why = chromium_missing_reason()
    if why is None:
        return
    if os.environ.get("CI"):
        pytest.fail(f"CI is set but the browser tests cannot run: {why}")
    pytest.skip(why)


@contextlib.contextmanager
def browser_stack(speed_factor: float, artifacts: Path):
    """One API + dashboard for a browser test module (:func:`require_browser` first), its
    logs under ``artifacts/logs``; stopped on exit."""
    require_browser()
    artifacts.mkdir(exist_ok=True)
    stack = start_stack(speed_factor=speed_factor, log_dir=artifacts / "logs")
    try:
        yield stack
    finally:
        stack.stop()


#: ``AFMTUNE_TEST_SHARED_BROWSER=0``: each :func:`chromium` launches a Chromium of its own
SHARED_BROWSER_ENV = "AFMTUNE_TEST_SHARED_BROWSER"


class BrowserLease:
    """A test module's use of the test process's one Chromium (:class:`SharedChromium`):
    ``new_page`` and ``new_context`` as on a Playwright ``Browser``, each page in a fresh
    context (cookies, storage, routes and cache of its own); ``close()`` closes every context
    it opened. Other attributes are the browser's."""

    def __init__(self, browser):
        self._browser = browser
        self._contexts: list = []

    def new_context(self, **options):
        ctx = self._browser.new_context(**options)
        self._contexts.append(ctx)
        return ctx

    def new_page(self, **options):
        page = self._browser.new_page(**options)  # its own context, closed with the page
        self._contexts.append(page.context)
        return page

    def close(self) -> None:
        from playwright.sync_api import Error

        while self._contexts:
            try:
                self._contexts.pop().close()
            except Error:  # closed already (with its page, or the browser went away)
                pass

    def __getattr__(self, name: str):
        return getattr(self._browser, name)


class SharedChromium:
    """One headless Chromium per test process (an xdist worker), lent to the browser test
    modules in turn (:meth:`lease`): launching Playwright's driver and Chromium once per
    process instead of once per module.

    Playwright's sync API keeps its event loop marked as this thread's running loop between
    calls, which makes ``asyncio.run`` (and anyio's test runner) refuse to start. So the mark
    is set only while a lease is out (as a module's own ``sync_playwright`` had it for the
    module's duration) and cleared when the last lease ends: the tests in between see no
    running loop, and nothing runs on Playwright's loop until the next lease."""

    def __init__(self):
        from playwright.sync_api import sync_playwright

        if asyncio._get_running_loop() is not None:
            raise RuntimeError("the shared Chromium cannot start inside a running event loop")
        self._manager = sync_playwright()
        self._playwright = self._manager.start()
        self._loop = asyncio._get_running_loop()  # the sync API's loop, marked by its calls
        self._leases = 0
        try:
            self._browser = launch_chromium(self._playwright)
        except BaseException:
            self._manager.__exit__()
            raise
        self._park()

    def _park(self) -> None:
        """No lease out: clear the running-loop mark (see the class docstring)."""
        if asyncio._get_running_loop() is self._loop:
            asyncio._set_running_loop(None)

    def _unpark(self) -> None:
        running = asyncio._get_running_loop()
        if running is None:
            asyncio._set_running_loop(self._loop)
        elif running is not self._loop:
            raise RuntimeError("a browser test cannot run inside another running event loop")

    @contextlib.contextmanager
    def lease(self):
        """A :class:`BrowserLease` on this Chromium (relaunched first if it went away)."""
        self._unpark()
        self._leases += 1
        lease = None
        try:
            if not self._browser.is_connected():
                self._browser = launch_chromium(self._playwright)
            lease = BrowserLease(self._browser)
            yield lease
        finally:
            try:
                if lease is not None:
                    lease.close()
            finally:
                self._leases -= 1
                if self._leases == 0:
                    self._park()

    def close(self) -> None:
        """Close Chromium and stop Playwright's driver."""
        self._unpark()
        try:
            self._browser.close()
        finally:
            self._manager.__exit__()
            asyncio._set_running_loop(None)


_SHARED_CHROMIUM: list[SharedChromium] = []  # at most one per process


def _shared_chromium() -> SharedChromium | None:
    """This process's :class:`SharedChromium` in a pytest run (started on first use), None
    outside pytest or with ``AFMTUNE_TEST_SHARED_BROWSER=0``."""
    if "pytest" not in sys.modules or os.environ.get(SHARED_BROWSER_ENV, "1") == "0":
        return None
    if not _SHARED_CHROMIUM:
        _SHARED_CHROMIUM.append(SharedChromium())
    return _SHARED_CHROMIUM[0]


def close_shared_chromium() -> None:
    """Close this process's shared Chromium, if one started (the test session's end)."""
    while _SHARED_CHROMIUM:
        _SHARED_CHROMIUM.pop().close()


@contextlib.contextmanager
def chromium():
    """A headless Chromium (Playwright) for a test module: in a pytest run a lease on the
    test process's one Chromium (:class:`SharedChromium`; the contexts it opened are closed
    on exit), else (or with ``AFMTUNE_TEST_SHARED_BROWSER=0``) a Chromium of its own,
    closed on exit."""
    shared = _shared_chromium()
    if shared is not None:
        with shared.lease() as lease:
            yield lease
        return
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            yield browser
        finally:
            browser.close()


def open_dashboard(browser, url: str, ready_js: str = READOUT_READY_JS):
    """A new 1400×900 page on the dashboard at ``url``, returned once ``ready_js`` holds
    (20 s per action, 60 s for the first render)."""
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.set_default_timeout(20_000)
    page.goto(url)
    page.wait_for_function(ready_js, timeout=60_000)
    return page


# --- driving viser's GUI -------------------------------------------------------------------

#: JS: resolves when the readout shows K_C == kc (data attribute written by the dashboard)
READOUT_KC_JS = "(kc) => { const e = document.getElementById('afm-readout'); return !!e && e.dataset.kc === kc; }"


def readout(page) -> dict:
    """The loop readout's data attributes and text (kc, gm, seq, text)."""
    return page.evaluate(
        """() => { const e = document.getElementById('afm-readout');
        if (!e) return null;
        return {kc: e.dataset.kc, gm: e.dataset.gm, seq: e.dataset.seq, text: e.innerText}; }"""
    )


def set_number(page, label: str, value: str) -> None:
    """Type ``value`` into viser's number input labelled ``label`` and commit it."""
    box = page.get_by_label(label, exact=True)
    box.fill(value)
    box.press("Enter")


def section_button(page, name: str):
    """The button of section ``name`` in the dashboard's "Section" button group."""
    group = page.locator(
        "xpath=//label[normalize-space()='Section']"
        "/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
    ).first
    return group.get_by_role("button", name=name, exact=True)


def open_tab(page, name: str) -> None:
    """Show the dashboard section ``name`` (its button in "Section"); returns once its
    folder is on the page."""
    section_button(page, name).click()
    # the folder's title bar: a Paper whose whole text is the title (a mention of the name
    # elsewhere, e.g. in a banner, must not count)
    title = re.compile(r"^\s*" + re.escape(name) + r"\s*$")
    page.locator(".mantine-Paper-root", has_text=title).first.wait_for()


def pick_option(page, label: str, option_text: str) -> None:
    """Choose the option containing ``option_text`` in viser's dropdown ``label``."""
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option").filter(has_text=option_text).first.click()


def have_chromium() -> bool:
    return shutil.which(CHROMIUM) is not None


def text_box(page, label: str):
    """The input of viser's text field labelled ``label`` (viser's text inputs carry no id
    for their label, so ``get_by_label`` does not find them)."""
    return page.locator(
        f"xpath=//label[normalize-space()='{label}']"
        "/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    ).first


def slider_root(page, label: str):
    """The Mantine slider root of viser's slider labelled ``label``."""
    uid = page.locator("label", has_text=label).first.get_attribute("for")
    return page.locator(f"[id='{uid}']")


#: JS: the uPlot whose title starts with ``prefix``: its title, scales, series labels, data
#: and the data's extent (what the dashboard sent, from viser's test points)
UPLOT_CHART_JS = r"""
(prefix) => {
  const reg = (window.__viserTestpoints || {}).uplots || {};
  for (const k of Object.keys(reg)) {
    const c = reg[k].chart;
    const t = c && c.root && c.root.querySelector('.u-title');
    if (!t || !t.textContent.startsWith(prefix)) continue;
    const d = c.data.map((s) => Array.from(s));
    const ext = (a) => a.length ? [Math.min(...a), Math.max(...a)] : null;
    return {title: t.textContent, x: [c.scales.x.min, c.scales.x.max],
            y: [c.scales.y.min, c.scales.y.max], n: d[0].length, xs: ext(d[0]),
            series: c.series.map((s) => s.label), data: d,
            ext: d.slice(1).map(ext)};
  }
  return null;
}
"""


def uplot_chart(page, prefix: str) -> dict | None:
    """The chart titled ``prefix…`` on ``page`` (:data:`UPLOT_CHART_JS`), None if none."""
    return page.evaluate(UPLOT_CHART_JS, prefix)


#: JS: the texts of viser's notifications (toasts) on the page now
NOTIFICATIONS_JS = (
    "() => Array.from(document.querySelectorAll('.mantine-Notification-root'))"
    ".map((e) => e.innerText.trim()).filter((t) => t)"
)


def download(page, click: Callable[[], None], *, timeout_ms: float = 20_000, stack=None):
    """The download that ``click()`` starts on ``page`` (Playwright's ``Download``). When
    none comes within ``timeout_ms``, an AssertionError that says what the page showed
    instead (its toasts: an export's refusal or error is one) and the tail of the
    ``stack``'s logs, rather than a bare timeout."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        with page.expect_download(timeout=timeout_ms) as dl:
            click()
        return dl.value
    except PlaywrightTimeout:
        toasts = page.evaluate(NOTIFICATIONS_JS)
        logs = stack.log_tail(20) if stack is not None else ""
        raise AssertionError(
            f"no download within {timeout_ms / 1e3:g} s; the page's toasts: {toasts!r}\n{logs}"
        ) from None

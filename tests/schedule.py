"""The order in which the xdist workers take the test modules: longest first.

``make test`` runs ``pytest -n 2 --dist loadfile``: each module goes whole to one worker,
and a worker that finishes takes the next module in the queue. xdist's default queue is
sorted by the number of tests per module, which puts the one-test modules last, and those
are the slowest ones here (a browser walk-through, the Docker environment build): the run
then ends with one worker busy for a minute and the other idle. Taking the longest modules
first (LPT scheduling) ends the run on short modules instead, so both workers finish within
seconds of each other.

The estimate of a module's seconds: what this checkout's last xdist run measured (kept in
the pytest cache, :class:`DurationRecorder`), else :data:`KNOWN_MODULE_S` (measured, for a fresh clone),
else a guess from its name and test count. Only the order depends on it: every test
runs either way.
"""

from __future__ import annotations

from collections import defaultdict

#: seconds of the longest modules on the 2-core CI machine (the other worker busy; from the
#: run of Dec 25 2026, stop 26). A hint for the order on a fresh clone only; the cache overrides it.
KNOWN_MODULE_S = {
    "tests/test_browser_dashboard.py": 55.0,
    "tests/test_browser_views.py": 52.0,
    "tests/test_browser_live_views.py": 51.0,
    "tests/test_docker_env.py": 49.0,
    "tests/test_browser_autotune.py": 45.0,
    "tests/test_one_fit.py": 42.0,
    "tests/test_docs_offline.py": 39.0,
    "tests/test_autotune_tune.py": 33.0,
    "tests/test_browser_suggest_preview.py": 32.0,
    "tests/test_browser_login.py": 31.0,
    "tests/test_browser_tuning.py": 26.0,
    "tests/test_http_hardening.py": 25.0,
    "tests/test_openapi_examples.py": 24.0,
    "tests/test_browser_zaxis.py": 23.0,
    "tests/test_browser_control.py": 23.0,
    "tests/test_browser_runs_exports.py": 22.0,
    "tests/test_browser_latency_views.py": 20.0,
    "tests/test_heavy_input.py": 19.0,
    "tests/test_autotune_meets_large_signal_gate.py": 17.0,
    "tests/test_tuning_report.py": 17.0,
    "tests/test_autotune_objective.py": 17.0,
    "tests/test_controller_extremes.py": 17.0,
    "tests/test_guided_path_e2e.py": 15.0,
    "tests/test_browser_ilc.py": 15.0,
    "tests/test_server_model.py": 15.0,
    "tests/test_twin_kc_limit.py": 14.0,
    "tests/test_server_twin.py": 12.0,
    "tests/test_bridge_hardening.py": 11.0,
    "tests/test_server_controller.py": 11.0,
    "tests/test_names.py": 11.0,
    "tests/test_autotune_e2e.py": 11.0,
    "tests/test_twin_plant_api.py": 11.0,
    "tests/test_twin_trends.py": 10.0,
    "tests/test_autotune_executor.py": 10.0,
    "tests/test_bench_ws_reader.py": 10.0,
    "tests/test_ready.py": 10.0,
    "tests/test_loop_analysis_speed_internals.py": 9.0,
    "tests/test_autotune_api.py": 8.0,
    "tests/test_server_scan.py": 8.0,
    "tests/test_durability.py": 8.0,
    "tests/test_fit_speed_order.py": 8.0,
    "tests/test_hints_exact.py": 7.0,
    "tests/test_frontend_client.py": 7.0,
}

#: guesses for a module missing from both: a browser module, or per test of another
BROWSER_MODULE_S = 30.0
PER_TEST_S = 0.1

CACHE_PREFIX = "afmtune/module-seconds/"


def module_of(nodeid: str) -> str:
    """``tests/test_x.py`` of ``tests/test_x.py::test_y[z]``."""
    return nodeid.split("::", 1)[0]


def _cache_key(module: str) -> str:
    return CACHE_PREFIX + module.replace("/", "_")


def estimate_s(module: str, n_tests: int, cache=None) -> float:
    """Estimated seconds of ``module`` (``n_tests`` tests); ``cache`` (pytest's) may be None."""
    if cache is not None:
        seen = cache.get(_cache_key(module), None)
        if isinstance(seen, (int, float)) and seen >= 0:
            return float(seen)
    if module in KNOWN_MODULE_S:
        return KNOWN_MODULE_S[module]
    if module.rsplit("/", 1)[-1].startswith("test_browser_"):
        return BROWSER_MODULE_S
    return PER_TEST_S * n_tests


def longest_first(workqueue: dict, cache=None) -> dict:
    """``workqueue`` (module → its tests, as xdist's scope scheduler keeps it) in the order
    longest estimated module first; ties keep their order."""
    modules = sorted(workqueue, key=lambda m: -estimate_s(m, len(workqueue[m]), cache))
    return {m: workqueue[m] for m in modules}


def make_scheduler(config, log):
    """xdist's ``--dist loadfile`` scheduler, taking the modules longest first (it reorders
    xdist's ``workqueue``; an xdist without one keeps its own order: only the order
    changes, never which tests run)."""
    from xdist.scheduler import LoadFileScheduling

    class LongestModulesFirst(LoadFileScheduling):
        _ordered = False

        def _assign_work_unit(self, node):
            queue = getattr(self, "workqueue", None)
            if not self._ordered and queue is not None:  # complete before the first assignment
                self._ordered = True
                ordered = longest_first(dict(queue), getattr(config, "cache", None))
                queue.clear()
                queue.update(ordered)
            super()._assign_work_unit(node)

    return LongestModulesFirst(config, log)


class DurationRecorder:
    """In the xdist controller: each module's summed setup, call and teardown seconds, stored
    in the pytest cache at the session's end for the modules whose every collected test
    reported (:func:`estimate_s` reads them)."""

    def __init__(self):
        self.collected: dict[str, set[str]] = {}
        self.reported: dict[str, set[str]] = defaultdict(set)
        self.seconds: dict[str, float] = defaultdict(float)

    def collection(self, ids) -> None:
        if self.collected:  # every worker sends the same collection
            return
        for nodeid in ids:
            self.collected.setdefault(module_of(nodeid), set()).add(nodeid)

    def add(self, report) -> None:
        module = module_of(report.nodeid)
        self.seconds[module] += float(report.duration)
        self.reported[module].add(report.nodeid)

    def save(self, cache) -> int:
        """Store the complete modules' seconds; how many."""
        n = 0
        for module, ids in self.collected.items():
            if ids and ids <= self.reported.get(module, set()):
                cache.set(_cache_key(module), round(self.seconds[module], 2))
                n += 1
        return n


class LongestFirstPlugin:
    """The pytest plugin (registered by tests/conftest.py when xdist is there): in the xdist
    controller, ``--dist loadfile`` takes the modules longest first and their seconds are
    recorded for the next run's order."""

    def __init__(self):
        self.durations: DurationRecorder | None = None

    def pytest_xdist_make_scheduler(self, config, log):
        if config.getvalue("dist") != "loadfile":
            return None
        self.durations = DurationRecorder()
        return make_scheduler(config, log)

    def pytest_xdist_node_collection_finished(self, node, ids):
        if self.durations is not None:
            self.durations.collection(ids)

    def pytest_runtest_logreport(self, report):
        if self.durations is not None:
            self.durations.add(report)

    def pytest_sessionfinish(self, session):
        cache = getattr(session.config, "cache", None)
        if self.durations is not None and cache is not None:
            self.durations.save(cache)

"""The xdist module order (tests/schedule.py): longest first, from the cache, the table or
a guess; durations recorded only for modules that ran whole."""

from __future__ import annotations

from types import SimpleNamespace

from tests.schedule import (
    BROWSER_MODULE_S,
    KNOWN_MODULE_S,
    PER_TEST_S,
    DurationRecorder,
    estimate_s,
    longest_first,
)


class FakeCache:
    """pytest's cache interface (get with a default, set), in memory."""

    def __init__(self):
        self.data: dict = {}

    def get(self, key, default):
        return self.data.get(key, default)

    def set(self, key, value):
        self.data[key] = value


def test_estimate_prefers_the_cache_then_the_table_then_a_guess():
    cache = FakeCache()
    known = "tests/test_docker_env.py"
    assert estimate_s(known, 1, cache) == KNOWN_MODULE_S[known]
    assert estimate_s("tests/test_browser_new_thing.py", 2, None) == BROWSER_MODULE_S
    assert estimate_s("tests/test_plain.py", 40, None) == 40 * PER_TEST_S
    rec = DurationRecorder()
    rec.collection([f"{known}::test_a"])
    rec.add(SimpleNamespace(nodeid=f"{known}::test_a", duration=3.25))
    assert rec.save(cache) == 1
    assert estimate_s(known, 1, cache) == 3.25


def test_longest_first_keeps_each_module_whole_and_ties_in_order():
    queue = {
        "tests/test_many_fast.py": {f"tests/test_many_fast.py::t{i}": False for i in range(30)},
        "tests/test_browser_a.py": {"tests/test_browser_a.py::t": False},
        "tests/test_docker_env.py": {"tests/test_docker_env.py::t": False},
        "tests/test_one.py": {"tests/test_one.py::t": False},
        "tests/test_browser_b.py": {"tests/test_browser_b.py::t": False},
    }
    ordered = longest_first(queue)
    # docker env (the table, 42 s) > browser guesses (30 s each, in their order) > 30 × 0.1 s > 0.1 s
    assert list(ordered) == [
        "tests/test_docker_env.py",
        "tests/test_browser_a.py",
        "tests/test_browser_b.py",
        "tests/test_many_fast.py",
        "tests/test_one.py",
    ]
    assert all(ordered[m] is queue[m] for m in queue)  # the same work units, untouched


def test_a_module_that_ran_in_part_is_not_recorded():
    rec = DurationRecorder()
    rec.collection(["tests/test_a.py::x", "tests/test_a.py::y", "tests/test_b.py::z"])
    rec.collection(["tests/test_other_worker_same_ids.py::ignored"])  # first collection wins
    for nodeid, d in (("tests/test_a.py::x", 1.0), ("tests/test_b.py::z", 0.5)):
        rec.add(SimpleNamespace(nodeid=nodeid, duration=d))  # setup, call, teardown add up
        rec.add(SimpleNamespace(nodeid=nodeid, duration=d))
    cache = FakeCache()
    assert rec.save(cache) == 1
    assert estimate_s("tests/test_b.py", 1, cache) == 1.0
    assert estimate_s("tests/test_a.py", 2, cache) == 2 * PER_TEST_S  # y never ran: a guess

"""Slider-drag coalescing: the latest value wins and at most one request is in flight."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from frontend.coalesce import Coalescer, merge_patch


class SlowServer:
    """Records calls; each takes ``delay`` s; counts concurrent calls."""

    def __init__(self, delay: float = 0.03, fail_on=()):
        self.delay = delay
        self.calls: list = []
        self.in_flight = 0
        self.max_in_flight = 0
        self.fail_on = set(fail_on)
        self._lock = threading.Lock()

    def __call__(self, value):
        with self._lock:
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
        try:
            time.sleep(self.delay)
            if isinstance(value, int) and value in self.fail_on:
                raise RuntimeError(f"server refused {value}")
            with self._lock:
                self.calls.append(value)
            return value * 10 if isinstance(value, int) else value
        finally:
            with self._lock:
                self.in_flight -= 1


def test_a_drag_sends_first_and_last_value_only_one_in_flight():
    srv = SlowServer(delay=0.05)
    c = Coalescer(srv)
    for v in range(1, 101):  # a fast drag: 100 updates within a few ms
        c.submit(v)
    assert c.wait_idle(5)
    assert srv.calls[0] == 1
    assert srv.calls[-1] == 100  # the value the user settled on always goes out
    assert len(srv.calls) <= 3  # not one request per step
    assert srv.max_in_flight == 1
    assert c.stats.submitted == 100
    assert c.stats.sent == len(srv.calls)
    assert c.stats.superseded == 100 - len(srv.calls)


def test_values_sent_are_in_submission_order_and_never_stale():
    srv = SlowServer(delay=0.01)
    c = Coalescer(srv)
    for v in range(50):
        c.submit(v)
        time.sleep(0.002)
    c.wait_idle(5)
    assert srv.calls == sorted(srv.calls)
    assert srv.calls[-1] == 49


def test_results_and_busy_flag():
    srv = SlowServer(delay=0.05)
    got = []
    c = Coalescer(srv, on_result=lambda v, r: got.append((v, r)))
    assert not c.busy
    c.submit(3)
    assert c.busy
    c.wait_idle(5)
    assert not c.busy
    assert got == [(3, 30)]


def test_merge_combines_patches_so_no_field_is_lost():
    srv = SlowServer(delay=0.05)
    c = Coalescer(srv, merge=merge_patch)
    c.submit({"kc": 1.0})  # goes out at once
    c.submit({"pid": {"kp": 10.0}})  # pending …
    c.submit({"kc": 2.0})  # … merged with this one
    c.submit({"pid": {"ki": 5.0}})
    c.wait_idle(5)
    assert srv.calls == [{"kc": 1.0}, {"kc": 2.0, "pid": {"kp": 10.0, "ki": 5.0}}]


def test_an_error_is_reported_and_the_next_value_still_goes_out():
    srv = SlowServer(delay=0.02, fail_on={2})
    errors = []
    c = Coalescer(srv, on_error=lambda v, e: errors.append((v, str(e))))
    c.submit(2)
    c.wait_idle(5)
    c.submit(3)
    c.wait_idle(5)
    assert errors == [(2, "server refused 2")]
    assert srv.calls == [3]
    assert c.stats.errors == 1


def test_many_threads_submitting_never_exceed_one_request():
    srv = SlowServer(delay=0.005)
    seq = iter(range(10_000))
    lock = threading.Lock()
    last = []

    with ThreadPoolExecutor(4) as pool:
        c = Coalescer(srv, executor=pool)

        def drag():
            for _ in range(100):
                with lock:
                    v = next(seq)
                    last[:] = [v]
                    c.submit(v)

        threads = [threading.Thread(target=drag) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert c.wait_idle(10)
    assert srv.max_in_flight == 1
    assert srv.calls[-1] == last[0]  # the newest submission was sent last
    assert len(srv.calls) < 400


def test_wait_idle_times_out_while_a_call_runs():
    srv = SlowServer(delay=0.3)
    c = Coalescer(srv)
    c.submit(1)
    assert c.wait_idle(0.05) is False
    assert c.wait_idle(5) is True


@pytest.mark.parametrize(
    ("old", "new", "out"),
    [
        ({"a": 1}, {"b": 2}, {"a": 1, "b": 2}),
        ({"a": {"x": 1}}, {"a": {"y": 2}}, {"a": {"x": 1, "y": 2}}),
        ({"a": {"x": 1}}, {"a": 5}, {"a": 5}),
        ({"a": 1}, {"a": {"x": 1}}, {"a": {"x": 1}}),
    ],
)
def test_merge_patch(old, new, out):
    assert merge_patch(old, new) == out
    assert merge_patch(old, {}) == old

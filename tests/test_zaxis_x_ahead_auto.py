"""ConstantForceScan's default ``x_ahead=None``: the x twin goes ahead on another core only
when one is free (:func:`afmcore.zaxis.sim.second_core_free`), and the frame is the same
either way (the frames themselves: tests/test_zaxis_generated.py, test_zaxis_frame_path.py)."""

import os

import pytest

from afmcore.zaxis import sim


@pytest.fixture
def machine(monkeypatch):
    """Set the CPUs this process may use and the 1-minute load average."""

    def set_(cpus: int, load: float):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cpus)), raising=False)
        monkeypatch.setattr(os, "getloadavg", lambda: (load, load, load))

    return set_


@pytest.mark.parametrize(
    "cpus, load, free",
    [(1, 0.0, False), (2, 0.5, True), (2, 1.0, True), (2, 1.01, False), (2, 9.0, False),
     (4, 2.9, True)],
)  # fmt: skip
def test_ahead_only_with_a_core_left_free(machine, cpus, load, free):
    machine(cpus, load)
    assert sim.second_core_free() is free


def test_not_in_a_pool_worker(machine, monkeypatch):
    """A daemonic process (a multiprocessing pool's worker) leaves the cores to its siblings."""
    import multiprocessing

    machine(2, 0.0)
    proc = multiprocessing.current_process()
    monkeypatch.setattr(proc, "_config", {**proc._config, "daemon": True})
    assert sim.second_core_free() is False


def test_no_load_average_no_guess(machine, monkeypatch):
    machine(2, 0.0)

    def unavailable():
        raise OSError("no load average here")

    monkeypatch.setattr(os, "getloadavg", unavailable)
    assert sim.second_core_free() is False


def test_the_default_decides_per_frame_and_forcing_wins(machine, monkeypatch):
    """``None`` asks :func:`second_core_free` at each frame; True/False are kept as given."""
    seen = []

    def no_lines():  # a generator (scan_frame closes it) with no x block
        yield from ()

    def ahead(x, max_lines):
        seen.append("ahead")
        return no_lines()

    def plain(x, max_lines, stop=None, batch_lines=None):
        seen.append("plain")
        return no_lines()

    monkeypatch.setattr(sim, "_x_blocks_ahead", ahead)
    monkeypatch.setattr(sim, "_x_blocks", plain)

    class _X:  # only what scan_frame reads before the blocks
        class scan:
            pixels = 4

        @staticmethod
        def sample():
            class T:
                height_nm = __import__("numpy").zeros((2, 2))
                x0_um = y0_um = 0.0
                dx_um = 1.0

            return T()

    for cpus, load, x_ahead in ((2, 0.2, None), (2, 5.0, None), (2, 0.2, False), (1, 9.0, True)):
        machine(cpus, load)
        scan = sim.ConstantForceScan(_X(), x_ahead=x_ahead)
        scan.scan_frame()  # no x lines: an empty frame
    assert seen == ["ahead", "plain", "plain", "ahead"]

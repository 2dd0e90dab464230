"""A completed frame makes three panels reload from the API (the Image panel's run lists,
the Runs table, the z axis's images while shown). At 150 Hz with 32 pixels a frame ends
about every 0.2 s (more on a sped-up twin), and a reload under load can take longer: one
pool task per frame queued faster than they finished (136 waiting after 19 s in a measured
run), and an export clicked meanwhile waited behind all of them (a CI run's download timed
out). Each reload is now coalesced: one at a time, once more after the frames that came
while it ran, so the last frame is always shown and the pool's queue stays short."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import pytest

from frontend.panels.image import ImagePanel
from frontend.panels.runs import RunsPanel
from frontend.panels.zaxis import ZAxisPanel

RELOAD_S = 0.1  # how long the stand-in reload takes
EVENTS = 40
EVENT_GAP_S = 0.005  # frames 5 ms apart: 20 of them per reload


@pytest.mark.parametrize(
    ("panel_cls", "reload_name", "shown"),
    [(ImagePanel, "refresh_runs", "Scan"), (RunsPanel, "load", "Scan"), (ZAxisPanel, "load_images", "Z axis")],
)  # fmt: skip
def test_a_burst_of_frames_is_one_reload_at_a_time_ending_after_the_last(
    panel_cls, reload_name, shown
):
    pool = ThreadPoolExecutor(max_workers=4)
    app = SimpleNamespace(
        server=SimpleNamespace(gui=None), api=None, pool=pool, shown_section=shown
    )
    try:
        panel = panel_cls(app)
        starts: list[float] = []
        running = []
        overlap = threading.Event()

        def reload(*_a, **_k) -> None:
            if running:
                overlap.set()
            running.append(1)
            starts.append(time.monotonic())
            time.sleep(RELOAD_S)
            running.pop()

        setattr(panel, reload_name, reload)  # the instance's: what the coalescer calls
        queued = []
        for _ in range(EVENTS):
            panel.on_event("frame", None)
            queued.append(pool._work_queue.qsize())
            time.sleep(EVENT_GAP_S)
        last_event = time.monotonic()
        deadline = last_event + 5
        while (running or not starts or starts[-1] < last_event - RELOAD_S) and (
            time.monotonic() < deadline
        ):
            time.sleep(0.01)
        time.sleep(RELOAD_S * 1.5)  # nothing more is due: no reload may start now
        # 40 frames over ≈ 0.2–0.3 s, reloads of 0.1 s one after another: ≤ 5 reloads
        # (one task per frame was 40), at least the first and one after the burst
        span_s = last_event - (starts[0] if starts else last_event)
        assert 2 <= len(starts) <= span_s / RELOAD_S + 2, (len(starts), span_s)
        assert not overlap.is_set()  # one at a time
        # the last reload started after the last frame could have been seen by the one
        # before: the newest frame is what the panel shows
        assert starts[-1] >= last_event - RELOAD_S
        assert max(queued) <= 2  # the pool's queue did not grow with the frames
    finally:
        pool.shutdown(wait=True)

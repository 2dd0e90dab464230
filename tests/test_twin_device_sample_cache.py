"""The twin device's sample cache under concurrent readers (the scan thread and request
threads of the sample preview)."""

from __future__ import annotations

import threading

from afmcore.twin.profile import default_twin_profile
from server.scanner.twin_device import SimTwinDevice


def test_concurrent_sample_reads_make_each_sample_once_and_share_it():
    dev = SimTwinDevice(default_twin_profile())
    keys = [(1.0 + 0.2 * (i % 3), i % 2) for i in range(12)]  # 6 distinct (size, seed) keys
    got: list = [None] * len(keys)
    errors: list = []
    start = threading.Barrier(len(keys))

    def read(i: int) -> None:
        try:
            start.wait(timeout=30)
            got[i] = dev.sample(*keys[i])
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=read, args=(i,)) for i in range(len(keys))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors
    by_key: dict = {}
    for k, s in zip(keys, got, strict=True):
        by_key.setdefault(k, []).append(s)
    # one object per key (made once, then shared), different keys give different samples
    assert all(all(s is v[0] for s in v) for v in by_key.values())
    assert len({id(v[0]) for v in by_key.values()}) == 6
    assert len(dev._samples) == 6

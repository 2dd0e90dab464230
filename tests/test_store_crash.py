"""Crash safety of the SQLite store: SIGKILL a writer repeatedly in the middle of writes.

The child writes runs (and designs, and the live settings) through ``server.store`` as
fast as it can and prints each run id right after its commit returned (acknowledged).
After every kill the database must pass ``PRAGMA integrity_check`` and hold every
acknowledged run, intact.
"""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from server.store import Store

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="needs SIGKILL")

CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from server.store import Store

    store = Store(sys.argv[1])
    rng = np.random.default_rng(int(sys.argv[2]))
    print("ready", flush=True)
    i = 0
    while True:
        i += 1
        img = rng.normal(size=(32, 32)).astype(np.float32)
        run_id = store.add_run(
            frame_id=i,
            controller={"kc": 1.0, "i": i},
            scan={"pixels": 32, "checksum": float(img.sum())},
            metrics={"e_max_pct": 1.0},
            image=img,
        )
        print(run_id, flush=True)
        if i % 7 == 0:
            store.put_kv("live", {"i": i})
        if i % 11 == 0:
            store.create_design(f"d{sys.argv[2]}-{i}", {"kc": i})
    """
)


def _kill_mid_write(db: Path, seed: int, run_s: float) -> list[int]:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    p = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(db), str(seed)],
        stdout=subprocess.PIPE,
        env=env,
    )
    assert p.stdout.readline().strip() == b"ready"
    time.sleep(run_s)
    p.send_signal(signal.SIGKILL)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == -signal.SIGKILL
    # a line ending in a newline was printed after its commit returned; a cut line was not
    return [int(s) for s in out.split(b"\n")[:-1] if s.strip()]


def test_sigkill_during_writes_loses_no_acknowledged_run(tmp_path):
    db = tmp_path / "afmtune.sqlite3"
    rng = random.Random(1)
    acknowledged: list[int] = []
    for round_ in range(8):
        acked = _kill_mid_write(db, round_, rng.uniform(0.15, 0.4))
        assert acked, "the child acknowledged nothing before it was killed"
        acknowledged.extend(acked)
        conn = sqlite3.connect(db)
        try:
            assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
            present = {r[0] for r in conn.execute("SELECT id FROM runs")}
        finally:
            conn.close()
        missing = set(acknowledged) - present
        assert not missing, f"round {round_}: acknowledged runs lost: {sorted(missing)[:10]}"
    store = Store(db)
    try:
        assert store.integrity_check() == "ok"
        for run_id in rng.sample(acknowledged, 20):
            run = store.get_run(run_id)
            img = store.get_run_image(run_id)
            assert img.shape == (32, 32) and img.dtype == np.float32
            assert float(img.sum()) == pytest.approx(run["scan"]["checksum"], rel=1e-5, abs=1e-4)
        assert len(acknowledged) == len(set(acknowledged))
    finally:
        store.close()

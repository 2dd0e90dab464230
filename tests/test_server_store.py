"""The SQLite store (WAL, synchronous=FULL) and the Gwyddion Simple Field writer."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from server.gsf import MAGIC, read_gsf, write_gsf
from server.store import DuplicateName, Store


def test_store_pragmas_runs_designs_kv(tmp_path):
    s = Store(tmp_path / "db.sqlite3")
    try:
        assert s.journal_mode() == "wal"
        assert s._conn().execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        img = np.arange(12, dtype=np.float32).reshape(3, 4)
        a = s.add_run(frame_id=1, controller={"kc": 1}, scan={"pixels": 4}, metrics={}, image=img)
        b = s.add_run(frame_id=2, controller={"kc": 2}, scan={"pixels": 4}, metrics={}, image=img)
        assert b > a and s.count_runs() == 2 and s.latest_run_id() == b
        assert [r["id"] for r in s.list_runs()] == [b, a]
        assert s.get_run(a)["image_shape"] == [3, 4]
        assert np.array_equal(s.get_run_image(a), img)
        assert s.get_run(999) is None and s.get_run_image(999) is None
        with pytest.raises(ValueError, match="image"):
            s.add_run(frame_id=3, controller={}, scan={}, metrics={}, image=np.zeros(3))
        with pytest.raises(ValueError):  # NaN never reaches the database as JSON
            s.add_run(frame_id=3, controller={"kc": float("nan")}, scan={}, metrics={}, image=img)
        d = s.create_design("x", {"kc": 1}, "n")
        with pytest.raises(DuplicateName):
            s.create_design("x", {"kc": 2})
        assert s.update_design(d["id"], notes="m")["notes"] == "m"
        assert s.update_design(12345, notes="m") is None
        assert s.delete_design(d["id"]) and not s.delete_design(d["id"])
        s.put_kv("live", {"a": 1})
        s.put_kv("live", {"a": 2})
        assert s.get_kv("live") == {"a": 2} and s.get_kv("nope", 7) == 7
        assert s.integrity_check() == "ok"
    finally:
        s.close()


def test_store_keeps_at_most_max_runs(tmp_path):
    s = Store(tmp_path / "db.sqlite3", keep_runs=3)
    try:
        ids = [
            s.add_run(frame_id=i, controller={}, scan={}, metrics={}, image=np.zeros((2, 2)))
            for i in range(5)
        ]
        assert s.run_ids() == ids[-3:]
    finally:
        s.close()


def test_store_is_shared_across_connections(tmp_path):
    s = Store(tmp_path / "db.sqlite3")
    run = s.add_run(frame_id=1, controller={}, scan={}, metrics={}, image=np.zeros((2, 2)))
    other = sqlite3.connect(tmp_path / "db.sqlite3")
    assert other.execute("SELECT id FROM runs").fetchall() == [(run,)]
    other.close()
    s.close()


@pytest.mark.parametrize("title", ["", "a", "ab", "abc", "abcd"])
def test_gsf_layout(title):
    img = np.random.default_rng(0).normal(size=(3, 5)).astype(np.float32)
    blob = write_gsf(img, 2.4e-6, 1.2e-6, z_units="V", title=title or None)
    assert blob.startswith(MAGIC)
    end = blob.index(b"\x00")
    header = blob[:end].decode()
    assert "XRes = 5\n" in header and "YRes = 3\n" in header
    assert "XReal = 2.4e-06\n" in header and "YReal = 1.2e-06\n" in header
    assert "XYUnits = m\n" in header and "ZUnits = V\n" in header
    pad = len(blob) - end - img.size * 4
    assert 1 <= pad <= 4 and (end + pad) % 4 == 0
    assert blob[end : end + pad] == b"\x00" * pad
    data = np.frombuffer(blob[end + pad :], dtype="<f4").reshape(3, 5)
    assert np.array_equal(data, img)  # little-endian float32, row 0 first
    back, meta = read_gsf(blob)
    assert np.array_equal(back, img) and meta["XRes"] == "5"


def test_gsf_refuses_bad_input():
    with pytest.raises(ValueError, match="x_real_m"):
        write_gsf(np.zeros((2, 2)), float("nan"), 1.0)
    with pytest.raises(ValueError, match="image"):
        write_gsf(np.zeros(4), 1.0, 1.0)
    with pytest.raises(ValueError, match="newline"):
        write_gsf(np.zeros((2, 2)), 1.0, 1.0, title="a\nb")

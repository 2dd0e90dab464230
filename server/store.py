"""SQLite store for runs (one per completed frame), named designs and the live settings.

Durability: WAL journal, ``synchronous=FULL``, one ``BEGIN IMMEDIATE … COMMIT`` per write.
A write method returns only after the commit, so an id it returned (an *acknowledged*
write) survives a crash or SIGKILL of the process right after. Each thread uses its own
connection (readers never block the writer in WAL mode).
"""

from __future__ import annotations

import io
import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Store", "DuplicateName", "encode_npy", "decode_npy"]

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    created_at REAL NOT NULL,
    frame_id INTEGER NOT NULL,
    controller TEXT NOT NULL,
    scan TEXT NOT NULL,
    metrics TEXT NOT NULL,
    info TEXT NOT NULL,
    image_rows INTEGER NOT NULL,
    image_cols INTEGER NOT NULL,
    image BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS designs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL UNIQUE,
    notes TEXT NOT NULL,
    controller TEXT NOT NULL,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS kv (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL,
    updated_at REAL NOT NULL
);
"""


class DuplicateName(ValueError):
    """A design with this name already exists."""


def encode_npy(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(image), allow_pickle=False)
    return buf.getvalue()


def decode_npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def _dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


class Store:
    """The AFMTune database at ``path`` (created with its directory if missing)."""

    def __init__(self, path: str | Path, max_runs: int = 0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.max_runs = int(max_runs)
        self._local = threading.local()
        self._conns: list[sqlite3.Connection] = []
        self._conns_lock = threading.Lock()
        self._write_lock = threading.Lock()
        conn = self._conn()
        mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise RuntimeError(f"store: could not enable WAL mode on {self.path} (got {mode})")
        conn.executescript(_SCHEMA)
        conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    # --- connections --------------------------------------------------------------------
    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(
                self.path, timeout=30.0, isolation_level=None, check_same_thread=False
            )
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA busy_timeout=30000")
            self._local.conn = conn
            with self._conns_lock:
                self._conns.append(conn)
        return conn

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        conn = self._conn()
        with self._write_lock:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    def close(self) -> None:
        with self._conns_lock:
            for c in self._conns:
                try:
                    c.close()
                except sqlite3.Error:
                    pass
            self._conns.clear()
        self._local = threading.local()

    def integrity_check(self) -> str:
        return str(self._conn().execute("PRAGMA integrity_check").fetchone()[0])

    def journal_mode(self) -> str:
        return str(self._conn().execute("PRAGMA journal_mode").fetchone()[0])

    # --- runs ---------------------------------------------------------------------------
    def add_run(
        self,
        *,
        frame_id: int,
        controller: dict,
        scan: dict,
        metrics: dict,
        image: np.ndarray,
        info: dict | None = None,
    ) -> int:
        """Store a completed frame; returns its id once committed."""
        img = np.asarray(image, dtype=np.float32)
        if img.ndim != 2:
            raise ValueError(f"image: expected a 2-D array, got shape {img.shape}")
        blob = encode_npy(img)
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO runs (created_at, frame_id, controller, scan, metrics, info,"
                " image_rows, image_cols, image) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    time.time(),
                    int(frame_id),
                    _dumps(controller),
                    _dumps(scan),
                    _dumps(metrics),
                    _dumps(info or {}),
                    int(img.shape[0]),
                    int(img.shape[1]),
                    blob,
                ),
            )
            run_id = int(cur.lastrowid)
            if self.max_runs > 0:
                conn.execute(
                    "DELETE FROM runs WHERE id <= (SELECT id FROM runs ORDER BY id DESC"
                    " LIMIT 1 OFFSET ?)",
                    (self.max_runs,),
                )
        return run_id

    @staticmethod
    def _run_row(row: sqlite3.Row) -> dict:
        return {
            "id": row["id"],
            "created_at": row["created_at"],
            "frame_id": row["frame_id"],
            "controller": json.loads(row["controller"]),
            "scan": json.loads(row["scan"]),
            "metrics": json.loads(row["metrics"]),
            "info": json.loads(row["info"]),
            "image_shape": [row["image_rows"], row["image_cols"]],
        }

    _RUN_COLS = "id, created_at, frame_id, controller, scan, metrics, info, image_rows, image_cols"

    def list_runs(self, limit: int = 50, offset: int = 0) -> list[dict]:
        rows = self._conn().execute(
            f"SELECT {self._RUN_COLS} FROM runs ORDER BY id DESC LIMIT ? OFFSET ?",
            (int(limit), int(offset)),
        )
        return [self._run_row(r) for r in rows]

    def count_runs(self) -> int:
        return int(self._conn().execute("SELECT COUNT(*) FROM runs").fetchone()[0])

    def run_ids(self) -> list[int]:
        return [int(r[0]) for r in self._conn().execute("SELECT id FROM runs ORDER BY id")]

    def get_run(self, run_id: int) -> dict | None:
        row = (
            self._conn()
            .execute(f"SELECT {self._RUN_COLS} FROM runs WHERE id = ?", (int(run_id),))
            .fetchone()
        )
        return None if row is None else self._run_row(row)

    def get_run_image(self, run_id: int) -> np.ndarray | None:
        row = self._conn().execute("SELECT image FROM runs WHERE id = ?", (int(run_id),)).fetchone()
        return None if row is None else decode_npy(row[0])

    def latest_run_id(self) -> int | None:
        row = self._conn().execute("SELECT MAX(id) FROM runs").fetchone()
        return None if row[0] is None else int(row[0])

    # --- designs ------------------------------------------------------------------------
    @staticmethod
    def _design_row(row: sqlite3.Row) -> dict:
        return {
            "id": row["id"],
            "name": row["name"],
            "notes": row["notes"],
            "controller": json.loads(row["controller"]),
            "created_at": row["created_at"],
            "updated_at": row["updated_at"],
        }

    def create_design(self, name: str, controller: dict, notes: str = "") -> dict:
        now = time.time()
        try:
            with self._write() as conn:
                cur = conn.execute(
                    "INSERT INTO designs (name, notes, controller, created_at, updated_at)"
                    " VALUES (?, ?, ?, ?, ?)",
                    (name, notes, _dumps(controller), now, now),
                )
                design_id = int(cur.lastrowid)
        except sqlite3.IntegrityError as exc:
            raise DuplicateName(f"name: a design named {name!r} already exists") from exc
        return self.get_design(design_id)  # type: ignore[return-value]

    def list_designs(self) -> list[dict]:
        rows = self._conn().execute("SELECT * FROM designs ORDER BY id")
        return [self._design_row(r) for r in rows]

    def get_design(self, design_id: int) -> dict | None:
        row = (
            self._conn().execute("SELECT * FROM designs WHERE id = ?", (int(design_id),)).fetchone()
        )
        return None if row is None else self._design_row(row)

    def update_design(
        self,
        design_id: int,
        *,
        name: str | None = None,
        controller: dict | None = None,
        notes: str | None = None,
    ) -> dict | None:
        try:
            with self._write() as conn:
                row = conn.execute(
                    "SELECT * FROM designs WHERE id = ?", (int(design_id),)
                ).fetchone()
                if row is None:
                    return None
                conn.execute(
                    "UPDATE designs SET name = ?, notes = ?, controller = ?, updated_at = ?"
                    " WHERE id = ?",
                    (
                        row["name"] if name is None else name,
                        row["notes"] if notes is None else notes,
                        row["controller"] if controller is None else _dumps(controller),
                        time.time(),
                        int(design_id),
                    ),
                )
        except sqlite3.IntegrityError as exc:
            raise DuplicateName(f"name: a design named {name!r} already exists") from exc
        return self.get_design(design_id)

    def delete_design(self, design_id: int) -> bool:
        with self._write() as conn:
            cur = conn.execute("DELETE FROM designs WHERE id = ?", (int(design_id),))
            return cur.rowcount > 0

    # --- key/value (the live settings, restored at start-up) ----------------------------
    def put_kv(self, key: str, value: Any) -> None:
        with self._write() as conn:
            conn.execute(
                "INSERT INTO kv (key, value, updated_at) VALUES (?, ?, ?)"
                " ON CONFLICT(key) DO UPDATE SET value = excluded.value,"
                " updated_at = excluded.updated_at",
                (key, _dumps(value), time.time()),
            )

    def get_kv(self, key: str, default: Any = None) -> Any:
        row = self._conn().execute("SELECT value FROM kv WHERE key = ?", (key,)).fetchone()
        return default if row is None else json.loads(row[0])

"""Where the sweeps run: in this process, on a local process pool, or on a Dask cluster.

Every task is a pure, importable function of a picklable argument (numbers, lists and
dicts, no shared state), and every random draw in a task comes from a seed derived from
its parameters (:func:`task_seed`), so the result is the same wherever and in whatever
order the tasks run. ``map`` returns the results in the order of the inputs.

* ``"serial"`` — a plain loop (tests, debugging);
* ``"local"`` — :class:`concurrent.futures.ProcessPoolExecutor` with the ``forkserver``
  start method (``spawn`` where there is none), at most 2 workers by default;
* ``"dask://HOST:PORT"`` — a ``distributed.Client`` on that scheduler (the optional
  ``dask`` extra); the workers need afmtune installed (same version).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import zlib
from collections.abc import Callable, Iterable

__all__ = ["TaskExecutor", "make_executor", "task_seed"]


def task_seed(root: int, *parts) -> int:
    """A 31-bit seed from the root seed and the task's parameters (CRC-32 of their repr)."""
    text = repr((int(root),) + tuple(parts)).encode()
    return zlib.crc32(text) & 0x7FFFFFFF


class TaskExecutor:
    """``map(fn, items, progress=None, stage="")`` → list of results, in order."""

    name = "serial"

    def map(self, fn: Callable, items: Iterable, progress=None, stage: str = "") -> list:
        items = list(items)
        out = []
        for i, it in enumerate(items):
            out.append(fn(it))
            if progress:
                progress(stage, i + 1, len(items))
        return out

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _PoolExecutor(TaskExecutor):
    name = "local"

    def __init__(self, max_workers: int = 2) -> None:
        from concurrent.futures import ProcessPoolExecutor

        methods = mp.get_all_start_methods()
        ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
        n = max(1, min(int(max_workers), os.cpu_count() or 1, 2))
        self._pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx)
        self.workers = n

    def map(self, fn, items, progress=None, stage=""):
        from concurrent.futures import as_completed

        items = list(items)
        futs = {self._pool.submit(fn, it): i for i, it in enumerate(items)}
        out: list = [None] * len(items)
        done = 0
        for f in as_completed(futs):
            out[futs[f]] = f.result()
            done += 1
            if progress:
                progress(stage, done, len(items))
        return out

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class _DaskExecutor(TaskExecutor):
    def __init__(self, address: str) -> None:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - the extra is optional
            raise RuntimeError(
                "executor: dask://… needs the optional extra: pip install 'afmtune[dask]'"
            ) from exc
        self.name = "dask://" + address
        self._client = Client("tcp://" + address, set_as_default=False, timeout="10s")

    def map(self, fn, items, progress=None, stage=""):
        items = list(items)
        futs = [self._client.submit(fn, it, pure=False) for it in items]
        out: list = []
        for f in futs:  # in submission order (the tasks still run in parallel)
            out.append(f.result())
            if progress:
                progress(stage, len(out), len(items))
        return out

    def close(self) -> None:
        self._client.close()


def make_executor(kind: str, max_workers: int = 2) -> TaskExecutor:
    """``"serial"``, ``"local"`` or ``"dask://HOST:PORT"`` (see the module docstring)."""
    if kind == "serial":
        return TaskExecutor()
    if kind == "local":
        return _PoolExecutor(max_workers)
    if kind.startswith("dask://"):
        return _DaskExecutor(kind.removeprefix("dask://"))
    raise ValueError(f"executor: expected serial, local or dask://HOST:PORT, got {kind!r}")

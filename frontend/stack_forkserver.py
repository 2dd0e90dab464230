"""A fork server for the test stacks: ``afmtune serve`` and ``afmtune ui`` without paying
Python's imports once per process.

Each browser test module starts its own API and dashboard (:func:`frontend.testing.start_stack`),
fresh processes on a fresh data dir, so no module sees another's state. Most of a process's
start-up is importing the web and numeric stack (NumPy, SciPy, numba, FastAPI, viser:
≈ 4 CPU-seconds for the pair). The fork server imports them once, with no thread running,
then forks one child per command: the child sets its environment, working directory, argv
and log file and runs :func:`afmtune.cli.main` as ``python -m afmtune …`` would, in a process
of its own with nothing run before it but imports (no app, no event loop, no state).

Protocol (JSON lines on the server's stdin/stdout):
``{"op": "spawn", "argv": [...], "env": {...}, "cwd": "...", "log": "..."}`` → ``{"pid": N}``;
``{"op": "poll", "pid": N}`` → ``{"returncode": int | null}``. The server reaps its children;
on end of input it terminates the ones still running and exits. The client side is
:class:`ForkServer` (``spawn`` returns a :class:`ForkedProcess`, which answers ``poll``,
``wait``, ``terminate`` and ``kill`` like a :class:`subprocess.Popen`).
"""

from __future__ import annotations

import gc
import json
import os
import signal
import subprocess
import sys
import threading
import time

#: what the children's commands import: the API (``serve``) and the dashboard (``ui``)
#: (and what the app imports as it starts: the twin scanner, the z axis, the offline docs)
PRELOAD = ("afmtune.cli", "afmtune.commands.serve", "afmtune.commands.ui", "server.app",
           "server.httpserver", "uvicorn", "frontend.app", "server.scanner.sim",
           "server.scanner.twin_device", "server.scanner.device_backend",
           "afmcore.zaxis.sim", "afmcore.zaxis.device", "fastapi_offline", "bridge.protocol")  # fmt: skip

_PR_SET_PDEATHSIG = 1


def _child(req: dict) -> None:
    """In the forked child: become ``python -m afmtune <argv>`` and never return."""
    code = 1
    try:
        os.chdir(req["cwd"])
        os.environ.clear()
        os.environ.update(req["env"])
        try:  # die with the fork server (as a Popen child would leak otherwise)
            import ctypes

            ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        except (OSError, AttributeError):
            pass
        log_fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        null_fd = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null_fd, 0)
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        os.close(log_fd)
        os.close(null_fd)
        import io

        sys.stdin = io.TextIOWrapper(io.FileIO(0, "r", closefd=False))
        # PYTHONUNBUFFERED, as the subprocess had it
        sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), write_through=True)
        sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), write_through=True)
        sys.argv = [sys.executable, *req["argv"]]
        import numpy as np

        np.random.seed()  # noqa: NPY002 - reseed the legacy global stream as a fresh process has it
        from afmtune.cli import main

        try:
            code = main(list(req["argv"]))
        except SystemExit as exc:
            code = exc.code
        code = code if isinstance(code, int) else (0 if code is None else 1)
    except BaseException:  # noqa: BLE001 - report it in the child's log, exit non-zero
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def serve_forever() -> None:
    """The fork server's loop (``python -c 'from frontend.stack_forkserver import
    serve_forever; serve_forever()'``): preload, then answer requests until stdin closes."""
    import importlib

    out = sys.stdout  # the protocol's channel: anything the imports print goes to stderr
    sys.stdout = sys.stderr
    for name in PRELOAD:
        importlib.import_module(name)
    # numba imports its typing and lowering registries on the first compile or cache load
    from numba.core.registry import cpu_target

    cpu_target.target_context.refresh()
    # the imports' objects into the permanent generation, inherited by every child: the API's
    # start-up collection (server.heavyreads.freeze_startup_heap) and any child's full pass
    # then walk only what the child made (≈ 0.2–0.7 s less per child), and no pass writes
    # to the shared pages (no copy-on-write of the whole heap)
    gc.collect()
    gc.freeze()
    if threading.active_count() != 1:  # forking a threaded process is not safe
        raise SystemExit(f"fork server: {threading.active_count()} threads after the imports")
    done: dict[int, int] = {}
    live: set[int] = set()

    def reap() -> None:
        while live:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            live.discard(pid)
            done[pid] = os.waitstatus_to_exitcode(status)

    print(json.dumps({"ready": True}), file=out, flush=True)
    try:
        for line in sys.stdin:
            req = json.loads(line)
            reap()
            if req["op"] == "spawn":
                pid = os.fork()
                if pid == 0:
                    _child(req)
                live.add(pid)
                answer = {"pid": pid}
            elif req["op"] == "poll":
                answer = {"returncode": done.get(req["pid"])}
            else:
                answer = {"error": f"unknown op {req['op']!r}"}
            print(json.dumps(answer), file=out, flush=True)
    finally:
        for pid in live:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        os._exit(0)  # skip tearing down the preloaded modules (seconds of finalizers)


class ForkedProcess:
    """A child of the fork server, driven like a :class:`subprocess.Popen`."""

    def __init__(self, server: ForkServer, pid: int, args: list[str]):
        self._server = server
        self.pid = pid
        self.args = args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._server.returncode(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(0.02)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The client of one fork server process (started here, with ``env``); thread-safe."""

    def __init__(self, env: dict[str, str], cwd: str | None = None):
        code = "from frontend.stack_forkserver import serve_forever; serve_forever()"
        self._proc = subprocess.Popen(
            [sys.executable, "-c", code],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            cwd=cwd,
            text=True,
        )
        self._lock = threading.Lock()
        self.env = dict(env)
        if not self._proc.stdout.readline():  # {"ready": true} once the imports are done
            raise RuntimeError(f"the fork server exited with {self._proc.wait()}")

    def _ask(self, req: dict) -> dict:
        with self._lock:
            if self._proc.poll() is not None:
                raise RuntimeError(f"the fork server exited with {self._proc.returncode}")
            self._proc.stdin.write(json.dumps(req) + "\n")
            self._proc.stdin.flush()
            answer = json.loads(self._proc.stdout.readline())
        if "error" in answer:
            raise RuntimeError(f"fork server: {answer['error']}")
        return answer

    def spawn(self, argv: list[str], env: dict[str, str], log: str, cwd: str) -> ForkedProcess:
        """``python -m afmtune <argv>`` with ``env`` in ``cwd``, stdout and stderr to ``log``."""
        pid = self._ask({"op": "spawn", "argv": argv, "env": env, "log": log, "cwd": cwd})["pid"]
        return ForkedProcess(self, pid, ["afmtune", *argv])

    def returncode(self, pid: int) -> int | None:
        return self._ask({"op": "poll", "pid": pid})["returncode"]

    def close(self) -> None:
        """End the server (it terminates its children still running)."""
        if self._proc.poll() is None:
            self._proc.stdin.close()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5)

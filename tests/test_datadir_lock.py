"""One server per data directory: a second ``afmtune serve`` on a directory in use exits
at once, non-zero, naming the directory; the lock dies with its holder (even SIGKILL)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import httpx
import pytest

from server.testing import serve_env
from tests.helpers import start_serve_forked as start_serve

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="needs flock and SIGKILL")

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 90.0  # liveness bounds for a loaded 2-core box
REFUSAL_TIMEOUT_S = 30.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    return serve_env()


def _serve_cmd(data_dir: Path, port: int) -> list[str]:
    return [sys.executable, "-m", "afmtune", "serve", "--no-ui", "--port", str(port)] + [
        "--data-dir",
        str(data_dir),
        "--log-level",
        "warning",
    ]


def _start(data_dir: Path) -> tuple[subprocess.Popen, str]:
    return start_serve(data_dir, _env(), START_TIMEOUT_S)


def _sigkill(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=30)


def test_second_server_on_a_data_dir_exits_at_once_and_lock_dies_with_holder(tmp_path):
    data = tmp_path / "data"
    first, url = _start(data)
    try:
        assert (data / "afmtune.lock").read_text().strip() == str(first.pid)
        port2 = _free_port()
        t0 = time.perf_counter()
        second = subprocess.run(
            _serve_cmd(data, port2),
            env=_env(),
            capture_output=True,
            text=True,
            timeout=REFUSAL_TIMEOUT_S,
        )
        exit_s = time.perf_counter() - t0
        assert second.returncode == 1, second.stderr[-2000:]
        assert str(data.resolve()) in second.stderr and "in use" in second.stderr
        assert f"process {first.pid}" in second.stderr
        with pytest.raises(httpx.HTTPError):  # it never served
            httpx.get(f"http://127.0.0.1:{port2}/api/v1/health", timeout=1)
        assert httpx.get(url + "/health", timeout=5).status_code == 200  # first unharmed
        # another spelling of the same directory is the same directory
        alias = subprocess.run(
            _serve_cmd(Path(str(data) + "/./"), _free_port()),
            env=_env(),
            capture_output=True,
            text=True,
            timeout=REFUSAL_TIMEOUT_S,
        )
        assert alias.returncode == 1 and "in use" in alias.stderr
    finally:
        _sigkill(first)
    assert first.returncode == -signal.SIGKILL
    third, url3 = _start(data)  # the kernel released the lock with the killed process
    try:
        assert httpx.get(url3 + "/health", timeout=5).status_code == 200
        assert (data / "afmtune.lock").read_text().strip() == str(third.pid)
    finally:
        third.send_signal(signal.SIGINT)
        third.wait(timeout=30)
    print(f"second serve refused in {exit_s:.2f} s")


HOLDER = textwrap.dedent(
    """
    import sys, time
    from server.datadir_lock import acquire_datadir_lock
    acquire_datadir_lock(sys.argv[1])
    acquire_datadir_lock(sys.argv[1])  # again in the same process: a no-op
    print("held", flush=True)
    time.sleep(60)
    """
)


def test_lock_module_refuses_a_second_process(tmp_path):
    env = _env()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(tmp_path)], stdout=subprocess.PIPE, env=env
    )
    try:
        assert holder.stdout.readline().strip() == b"held"
        probe = subprocess.run(
            [
                sys.executable,
                "-c",
                "import sys\nfrom server.datadir_lock import lock_data_dir\n"
                "sys.exit(0 if lock_data_dir(sys.argv[1], 'probe') else 1)",
                str(tmp_path),
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=REFUSAL_TIMEOUT_S,
        )
        assert probe.returncode == 1
        assert probe.stderr.startswith(f"probe: data directory {tmp_path.resolve()} is in use")
    finally:
        _sigkill(holder)

"""The test stacks' fork server (:mod:`frontend.stack_forkserver`): a forked ``afmtune``
child gets the argv, environment, working directory and log file it was given, exits with
its command's code, and answers poll/wait/terminate like a Popen."""

from __future__ import annotations

import os
import signal
import subprocess

import pytest

from frontend.stack_forkserver import ForkServer
from frontend.testing import fork_server, free_port


@pytest.fixture(scope="module")
def forks() -> ForkServer:
    """This process's fork server, the one its test stacks come from."""
    server = fork_server()
    assert server is not None, "the fork server did not start (see the warning)"
    return server


def test_child_runs_the_command_with_its_env_cwd_and_log(forks, tmp_path):
    log = tmp_path / "bad-api.log"
    env = dict(forks.env, AFM_COOKIE_SECURE="sometimes")  # refused by `afmtune ui`
    p = forks.spawn(["ui", "--api", "http://127.0.0.1:1"], env, str(log), str(tmp_path))
    assert p.wait(timeout=30) == 2
    assert "AFM_COOKIE_SECURE: expected auto, on or off, got 'sometimes'" in log.read_text()
    # the same command without the bad variable gets past it: the URL check refuses next
    log2 = tmp_path / "bad-url.log"
    q = forks.spawn(["ui", "--api", "ftp://x"], forks.env, str(log2), str(tmp_path))
    assert q.wait(timeout=30) == 2
    assert "afmtune ui: --api: expected a URL like" in log2.read_text()
    assert "AFM_COOKIE_SECURE" not in log2.read_text()  # nothing left over from the first


def test_running_child_polls_none_then_terminates(forks, tmp_path):
    log = tmp_path / "ui.log"
    # a dashboard waiting for an API that is not there: runs until it is told to stop
    argv = ["ui", "--api", "http://127.0.0.1:1", "--port", str(free_port())]
    p = forks.spawn(argv, forks.env, str(log), str(tmp_path))
    try:
        assert p.poll() is None
        with pytest.raises(subprocess.TimeoutExpired):
            p.wait(timeout=0.3)
        assert os.readlink(f"/proc/{p.pid}/cwd") == str(tmp_path)
    finally:
        p.terminate()
    assert p.wait(timeout=30) == -signal.SIGTERM
    assert p.poll() == -signal.SIGTERM
    p.kill()  # a no-op once it has exited

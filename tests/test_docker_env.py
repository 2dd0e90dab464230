"""Build the environment the Dockerfile describes — its COPY list, its pip install, in a
fresh venv — and start its CMD; then run its HEALTHCHECK command against it.

No Docker engine runs on these machines, so this is the closest faithful check: a missing
COPY, a missing dependency or a broken CMD fails here.
"""

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dockerfile_lines():
    return re.sub(r"\\\n", " ", (ROOT / "Dockerfile").read_text()).splitlines()


def test_dockerfile_environment_builds_and_serves(tmp_path):
    lines = _dockerfile_lines()
    app_dir = tmp_path / "app"
    app_dir.mkdir()
    # COPY <src...> <dest>, relative to WORKDIR /app
    for line in lines:
        if line.startswith("COPY "):
            *srcs, dest = line.split()[1:]
            for src in srcs:
                s = ROOT / src
                target = app_dir / s.name if dest in ("./", ".") else app_dir / dest
                if s.is_dir():
                    shutil.copytree(s, target, ignore=shutil.ignore_patterns("__pycache__"))
                else:
                    shutil.copy2(s, target)
    pip_lines = [ln for ln in lines if ln.startswith("RUN pip install")]
    assert pip_lines, "Dockerfile must pip install the project"
    extras = re.search(r'pip install "?(\.[^"\s]*)"?', pip_lines[0]).group(1)
    venv = tmp_path / "venv"
    # a venv without its own pip (ensurepip: seconds), filled by this interpreter's pip
    # (`pip --python`), which resolves and installs exactly what the image's pip would;
    # no byte-compiling of the ~30,000 installed files (half the install time): the server
    # below compiles only the modules it imports
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-compile",
         extras],
        cwd=app_dir,
        capture_output=True,
        text=True,
        timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    # the install went into the fresh venv (not this interpreter's environment)
    site = subprocess.run(
        [str(py), "-c", "import afmtune, sys; print(afmtune.__file__)"],
        cwd=tmp_path, capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert site.returncode == 0 and site.stdout.startswith(str(venv)), site.stdout + site.stderr

    cmd = json.loads(next(ln for ln in lines if ln.startswith("CMD "))[4:])
    env_lines = " ".join(ln[4:] for ln in lines if ln.startswith("ENV "))
    env = os.environ.copy()
    for k, v in re.findall(r"(\w+)=(\S+)", env_lines):
        env[k] = v
    data = tmp_path / "data"
    data.mkdir()
    env["AFM_DATA_DIR"] = str(data)
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba")
    env["AFM_API_TOKEN"] = "docker-env-test-token-0123456789"
    env["PATH"] = f"{venv / 'bin'}:{env['PATH']}"
    env.pop("PYTHONPATH", None)
    port, ui_port = _free_port(), _free_port()
    # same command, with free ports and the temp data dir in place of 8000/8080 and /data
    argv = list(cmd)
    for flag, val in (("--port", port), ("--ui-port", ui_port), ("--data-dir", data)):
        argv[argv.index(flag) + 1] = str(val)
    run_dir = tmp_path / "elsewhere"  # not the source dir: use the installed package
    run_dir.mkdir()
    proc = subprocess.Popen(
        argv, cwd=run_dir, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        hc = next(ln for ln in lines if ln.startswith("HEALTHCHECK"))
        hc_cmd = hc.split(" CMD ", 1)[1].replace("8000", str(port))
        ok = False
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            h = subprocess.run(hc_cmd, shell=True, env=env, cwd=run_dir, capture_output=True)
            if h.returncode == 0:
                ok = True
                break
            time.sleep(0.2)
        assert ok, (
            f"healthcheck never passed; server output:\n{proc.stdout.read() if proc.poll() is not None else ''}"
        )
        # the token is enforced inside the container's command line
        import urllib.error
        import urllib.request

        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/controller", timeout=5)
        assert e.value.code == 401
        req = urllib.request.Request(
            f"http://127.0.0.1:{port}/api/v1/controller",
            headers={"Authorization": f"Bearer {env['AFM_API_TOKEN']}"},
        )
        assert urllib.request.urlopen(req, timeout=5).status == 200
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()

"""The reverse proxy of ``deploy/nginx.conf.template``, run on loopback for a benchmark or a test.

The template is what docker-compose.yml's ``front`` service serves: the official nginx
image runs it through ``envsubst`` with the service's ``AFM_FRONT_*`` variables
(:func:`envsubst` does the same here). :func:`compose_front_env` reads those variables from
the compose file; :func:`loopback_config` renders the template with them, only the listen
addresses and upstreams replaced by loopback ports, and its pid, logs, temporary files,
asset cache and optional TLS include moved under a prefix directory. Every limit stays as
shipped, so what is measured and tested is what compose runs. :func:`nginx_front` starts it
(``daemon off``) and stops it.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "deploy" / "nginx.conf.template"
COMPOSE = ROOT / "docker-compose.yml"
#: the variables the template takes (the image's NGINX_ENVSUBST_FILTER)
FRONT_VARS = ("AFM_FRONT_UI_LISTEN", "AFM_FRONT_API_LISTEN", "AFM_FRONT_UI_UPSTREAM",
              "AFM_FRONT_API_UPSTREAM")  # fmt: skip
#: the optional TLS include of the template (README § "The front")
TLS_INCLUDE = "/etc/nginx/afmtune-tls[.]conf"

_PLACEHOLDER = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}|\$([A-Za-z_][A-Za-z0-9_]*)")
_COMPOSE_VALUE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def envsubst(text: str, env: dict[str, str], prefix: str = "AFM_FRONT_") -> str:
    """``text`` with ``$NAME`` and ``${NAME}`` replaced for the names in ``env`` (what GNU
    envsubst does with a list of variables, as the image passes it); ValueError naming any
    ``prefix`` variable left without a value (nginx would refuse it as an unknown variable)."""

    def sub(m: re.Match) -> str:
        name = m.group(1) or m.group(2)
        return env[name] if name in env else m.group(0)

    out = _PLACEHOLDER.sub(sub, text)
    left = sorted({m.group(1) or m.group(2) for m in _PLACEHOLDER.finditer(out)})
    left = [n for n in left if n.startswith(prefix)]
    if left:
        raise ValueError(f"{CONF.name}: no value for {', '.join(left)}")
    return out


def compose_value(value) -> str:
    """A compose environment value with ``${VAR:-default}`` taken at its default (what
    ``docker compose`` uses when VAR is not set)."""
    return _COMPOSE_VALUE.sub(lambda m: m.group(2) or "", str(value))


def compose_front_env() -> dict[str, str]:
    """The ``front`` service's template variables, as docker-compose.yml sets them."""
    import yaml

    env = yaml.safe_load(COMPOSE.read_text())["services"]["front"]["environment"]
    return {k: compose_value(v) for k, v in env.items() if k.startswith("AFM_FRONT_")}


def loopback_config(
    text: str, *, api_port: int, ui_port: int, listen_api: int, listen_ui: int, prefix: Path,
    tls: bool = False,
) -> str:  # fmt: skip
    """The template's text rendered with compose's variables, made servable on loopback
    (module docstring). ``tls``: the listen lines get ``ssl`` (the TLS include, under
    ``prefix``, must then hold the certificate lines)."""
    env = compose_front_env()
    missing = [v for v in FRONT_VARS if v not in env]
    if missing:
        raise ValueError(f"{COMPOSE.name}: the front's environment lacks {', '.join(missing)}")
    ssl = " ssl" if tls else ""
    env.update(
        AFM_FRONT_UI_LISTEN=f"127.0.0.1:{listen_ui}{ssl}",
        AFM_FRONT_API_LISTEN=f"127.0.0.1:{listen_api}{ssl}",
        AFM_FRONT_UI_UPSTREAM=f"127.0.0.1:{ui_port}",
        AFM_FRONT_API_UPSTREAM=f"127.0.0.1:{api_port}",
    )
    out = envsubst(text, env)
    if out.count(TLS_INCLUDE) != 2 or "/var/cache/nginx/afmtune" not in out:
        raise ValueError(f"{CONF}: the TLS include or the cache path was not found")
    out = out.replace(TLS_INCLUDE, str(prefix / "afmtune-tls[.]conf"))
    out = out.replace("/var/cache/nginx/afmtune", str(prefix / "cache"))
    paths = "\n".join(
        f"    {k}_temp_path {prefix / k};"
        for k in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
    )
    head = f"pid {prefix / 'nginx.pid'};\nerror_log {prefix / 'error.log'} warn;\n"
    out = out.replace("http {\n", f"http {{\n    access_log off;\n{paths}\n", 1)
    return head + out


def nginx_binary() -> str | None:
    """The nginx executable: on PATH, or Debian's /usr/sbin/nginx (not on a user's PATH)."""
    found = shutil.which("nginx")
    if found:
        return found
    return "/usr/sbin/nginx" if os.access("/usr/sbin/nginx", os.X_OK) else None


def nginx_missing() -> str | None:
    """None when nginx is installed, else how to install it."""
    return None if nginx_binary() else "nginx is not installed (apt-get install nginx)"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def nginx_front(api_port: int, ui_port: int):
    """Serve ``deploy/nginx.conf.template`` (as compose renders it) on loopback in front of ``api_port``/``ui_port``; yields
    (API front port, dashboard front port). Its files live in a fresh directory under the
    system's temporary directory (removed on exit): nginx's workers (``nobody`` when it is
    started as root) write temporary files and the cache there, so every directory above
    it must be one they can enter (pytest's ``tmp_path`` is not)."""
    import tempfile

    prefix = Path(tempfile.mkdtemp(prefix="afm-front-"))
    os.chmod(prefix, 0o777)
    listen_api, listen_ui = _free_port(), _free_port()
    conf = prefix / "nginx.conf"
    conf.write_text(
        loopback_config(
            CONF.read_text(),
            api_port=api_port,
            ui_port=ui_port,
            listen_api=listen_api,
            listen_ui=listen_ui,
            prefix=prefix,
        )
    )
    proc = subprocess.Popen(
        [nginx_binary() or "nginx", "-p", str(prefix), "-c", str(conf), "-g", "daemon off;"],
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with (
                contextlib.suppress(OSError),
                socket.create_connection(("127.0.0.1", listen_api), 0.2),
            ):
                break
            if proc.poll() is not None:
                raise RuntimeError(f"nginx exited: {proc.stderr.read().decode()[-500:]}")
            time.sleep(0.05)
        yield listen_api, listen_ui
    finally:
        proc.send_signal(signal.SIGQUIT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(prefix, ignore_errors=True)

"""The Dockerfile and docker-compose.yml, checked as far as a machine without a Docker
engine allows: parsed, and their commands checked against the real CLI parser. The
compose file ships the front (nginx, ``deploy/nginx.conf.template``) as its only published
service, on loopback; the dashboard trusts the front's fixed address on the declared subnet
and nothing else; every variable the compose file passes is in README § Settings
(tests/test_deploy_front.py runs the front's rendered file with a real nginx)."""

import ipaddress
import re
import shlex
from pathlib import Path

import pytest
import yaml

from afmtune.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]


def _dockerfile():
    text = (ROOT / "Dockerfile").read_text()
    # join continuation lines
    return re.sub(r"\\\n", " ", text)


def _instr(text, name):
    return [line[len(name) :].strip() for line in text.splitlines() if line.startswith(name + " ")]


def _parse_cli(argv):
    assert argv[0] == "afmtune"
    return build_parser(only=argv[1]).parse_args(argv[1:])


def test_dockerfile_slim_non_root_healthcheck():
    text = _dockerfile()
    assert re.match(r"python:3\.1[1-9]-slim", _instr(text, "FROM")[0])
    users = _instr(text, "USER")
    assert users and users[-1] not in ("root", "0")
    assert "useradd" in text and users[-1] in text
    hc = _instr(text, "HEALTHCHECK")
    assert hc and "/api/v1/health" in hc[0]
    # everything the CMD imports is copied into the image
    for pkg in ("afmcore", "server", "frontend", "bridge", "afmtune"):
        assert re.search(rf"COPY {pkg} ", text), pkg


def test_dockerfile_cmd_is_a_valid_serve_command():
    cmd = yaml.safe_load(_instr(_dockerfile(), "CMD")[0])  # JSON array form
    args = _parse_cli(cmd)
    assert args.command == "serve"
    assert args.host == "0.0.0.0" and args.port == 8000 and args.ui_port == 8080
    assert args.data_dir == "/data"
    assert "EXPOSE 8000 8080" in _dockerfile()
    assert 'VOLUME ["/data"]' in _dockerfile()


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_compose_services(compose):
    assert set(compose["services"]) == {"dashboard", "bridge", "front"}
    assert "afmtune-data" in compose["volumes"]


def _default(value) -> str:
    """A compose value at its default (``${VAR:-default}`` → default)."""
    from bench._front import compose_value

    return compose_value(value)


def test_the_front_is_the_only_published_service_on_loopback(compose):
    services = compose["services"]
    assert [name for name, svc in services.items() if "ports" in svc] == ["front"]
    front = services["front"]
    assert re.fullmatch(r"nginx:1\.\d+(\.\d+)?-alpine", front["image"]), front["image"]
    env = {k: _default(v) for k, v in front["environment"].items()}
    published = {}
    for p in front["ports"]:
        host_ip, host_port, container_port = p.split(":")
        assert host_ip == "127.0.0.1", p
        published[container_port] = host_port
    # the front listens where its ports are published, as the API's and the dashboard's
    assert published == {env["AFM_FRONT_API_LISTEN"]: "8000", env["AFM_FRONT_UI_LISTEN"]: "8080"}
    # its upstreams are the dashboard service's ports (serve's --port / --ui-port), exposed
    # on the compose network only
    d = services["dashboard"]
    args = _parse_cli(d["command"])
    assert env["AFM_FRONT_API_UPSTREAM"] == f"dashboard:{args.port}"
    assert env["AFM_FRONT_UI_UPSTREAM"] == f"dashboard:{args.ui_port}"
    assert {str(p) for p in d["expose"]} == {str(args.port), str(args.ui_port)}
    # started, not healthy: the dashboard's health check is readiness, and a scanner that is
    # not ready must still leave its page reachable
    assert front["depends_on"]["dashboard"]["condition"] == "service_started"
    hc = front["healthcheck"]["test"]
    assert hc[0] == "CMD" and hc[-1] == (
        f"http://127.0.0.1:{env['AFM_FRONT_API_LISTEN']}/api/v1/health"
    )


def test_the_front_mounts_the_template_the_tests_render(compose):
    from bench._front import CONF, FRONT_VARS, envsubst

    front = compose["services"]["front"]
    env = front["environment"]
    assert env["NGINX_ENVSUBST_OUTPUT_DIR"] == "/etc/nginx"  # the whole nginx.conf
    mounts = [v.split(":") for v in front["volumes"]]
    assert ["./deploy/nginx.conf.template", "/etc/nginx/templates/nginx.conf.template", "ro"] in (
        mounts
    )
    source = ROOT / mounts[0][0]
    assert source.is_file() and source.resolve() == CONF.resolve()
    # the image substitutes the variables matching its filter: every one the template
    # uses is set, and the filter spares nginx's own $variables
    used = set(re.findall(r"\$\{(\w+)\}", CONF.read_text()))
    assert used == set(FRONT_VARS), used
    assert all(re.search(env["NGINX_ENVSUBST_FILTER"], v) for v in used)
    assert not re.search(env["NGINX_ENVSUBST_FILTER"], "remote_addr")
    rendered = envsubst(CONF.read_text(), {k: _default(v) for k, v in env.items()})
    assert "server dashboard:8080;" in rendered and "listen 8080 sndbuf=64k;" in rendered
    assert "$remote_addr" in rendered and "$http_host" in rendered


def test_the_dashboard_trusts_the_fronts_fixed_address_only(compose):
    net = compose["services"]["front"]["networks"]["afmtune"]["ipv4_address"]
    front_ip = ipaddress.ip_address(_default(net))
    subnets = [
        ipaddress.ip_network(_default(c["subnet"]))
        for c in compose["networks"]["afmtune"]["ipam"]["config"]
    ]
    assert any(front_ip in s for s in subnets), (front_ip, subnets)
    assert all(s.is_private for s in subnets)
    trusted = _default(compose["services"]["dashboard"]["environment"]["AFM_TRUSTED_PROXIES"])
    assert [ipaddress.ip_network(t.strip()) for t in trusted.split(",")] == [
        ipaddress.ip_network(f"{front_ip}/32")
    ]
    # the same variable sets both, so overriding it moves them together
    assert compose["services"]["dashboard"]["environment"]["AFM_TRUSTED_PROXIES"] == net
    for name, svc in compose["services"].items():  # every service on that one network
        assert "afmtune" in svc["networks"], name
    # the server accepts the value as it parses AFM_TRUSTED_PROXIES
    from server.settings import ServerSettings

    assert ServerSettings(trusted_proxies=trusted).trusted_proxies == [f"{front_ip}/32"]


def _readme_settings() -> str:
    text = (ROOT / "README.md").read_text()
    start = text.index("\n## Settings\n")
    return text[start : text.index("\n## ", start + 1)]


def test_every_variable_compose_passes_is_in_readme_settings(compose):
    text = (ROOT / "docker-compose.yml").read_text()
    names = set(re.findall(r"\$\{(\w+)", text))  # interpolated from the shell or .env
    for svc in compose["services"].values():
        names |= set(svc.get("environment", {}))
    settings = _readme_settings()
    missing = sorted(n for n in names if f"`{n}`" not in settings)
    assert not missing, f"README § Settings lacks {missing}"
    # and each is a row of its tables, not a passing mention
    rows = {m for m in re.findall(r"^\| `(\w+)`", settings, flags=re.M)}
    assert names <= rows, sorted(names - rows)
    assert "AFM_FRONT_ADDRESS" in names and "AFM_MAX_WEBSOCKETS_PER_ADDRESS" in names


def test_compose_bridge_command(compose):
    b = compose["services"]["bridge"]
    args = _parse_cli(b["command"])
    assert args.command == "bridge" and args.device == "sim" and args.host == "0.0.0.0"
    assert str(args.port) in [str(p) for p in b["expose"]]


def test_compose_dashboard_command_matches_bridge_and_volume(compose):
    d = compose["services"]["dashboard"]
    args = _parse_cli(d["command"])
    assert args.command == "serve"
    bridge_port = _parse_cli(compose["services"]["bridge"]["command"]).port
    assert args.scanner == f"bridge://bridge:{bridge_port}"
    # the named volume is mounted where --data-dir points
    mounts = [v.split(":") for v in d["volumes"]]
    assert ["afmtune-data", args.data_dir] in mounts
    # no published ports: only the front's (test_the_front_is_the_only_published_service…)
    assert "ports" not in d
    # the API token comes from the environment, never hard-coded
    tok = d["environment"]["AFM_API_TOKEN"]
    assert tok.startswith("${AFM_API_TOKEN")
    assert d["depends_on"]["bridge"]


def test_readme_documents_compose():
    text = (ROOT / "README.md").read_text()
    assert "docker compose up" in text
    assert "AFM_API_TOKEN" in text
    assert shlex.split("make run") and "make run" in text and "make test" in text

"""The Dockerfile and docker-compose.yml, checked as far as a machine without a Docker
engine allows: parsed, and their commands checked against the real CLI parser."""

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
    assert set(compose["services"]) == {"dashboard", "bridge"}
    assert "afmtune-data" in compose["volumes"]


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
    # ports published on loopback map to the CLI's ports
    published = {tuple(p.split(":")[-2:]) for p in d["ports"]}
    assert (str(args.port), str(args.port)) in published
    assert (str(args.ui_port), str(args.ui_port)) in published
    assert all(p.startswith("127.0.0.1:") for p in d["ports"])
    # the API token comes from the environment, never hard-coded
    tok = d["environment"]["AFM_API_TOKEN"]
    assert tok.startswith("${AFM_API_TOKEN")
    assert d["depends_on"]["bridge"]


def test_readme_documents_compose():
    text = (ROOT / "README.md").read_text()
    assert "docker compose up" in text
    assert "AFM_API_TOKEN" in text
    assert shlex.split("make run") and "make run" in text and "make test" in text

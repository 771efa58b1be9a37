"""compose.yaml: Debian's compose v1 validates it (``docker-compose -f compose.yaml config``, no
engine needed), every service's command is accepted by the argument parser of the module it
runs with its own credentials file, the router's configuration made by ``python -m
platoon.common.credentials`` loads in Zenoh (authentication, deny-by-default access control, and
with ``--tls`` mutual TLS), and the Dockerfile copies every package the roles use.

``docker-compose`` is installed by .ci/run (``apt-get install -y docker-compose``); without it the
validation test is skipped with that reason, and the command checks read compose.yaml's one-line
JSON-style command lists themselves (no YAML library needed).
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh
from platoon.common.credentials import main as make_credentials
from platoon.model.scenario import load_scenario
from platoon.tools.agents import parse_ids
from platoon.tools.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "compose.yaml"
SERVICES = {"router", "recorder", "world", "leader", "agents-a", "agents-b"}
needs_compose = pytest.mark.skipif(
    shutil.which("docker-compose") is None,
    reason="docker-compose (Debian's compose v1) is not installed: apt-get install -y "
    "docker-compose (.ci/run does)",
)


def _default(match: re.Match) -> str:
    return match.group(2) or ""


def interpolate(text: str) -> str:
    """``${NAME:-default}`` -> default (what compose does with NAME unset)."""
    return re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}", _default, text)


def service_commands() -> dict[str, list[str]]:
    """Each service's command, read from compose.yaml's ``command: [...]`` lines."""
    out: dict[str, list[str]] = {}
    service = None
    in_services = False
    for line in COMPOSE.read_text().splitlines():
        if line.startswith("services:"):
            in_services = True
            continue
        if in_services and re.fullmatch(r"  [A-Za-z0-9_-]+:", line):
            service = line.strip()[:-1]
        m = re.fullmatch(r"    command: (\[.*\])", line)
        if in_services and service and m:
            out[service] = json.loads(interpolate(m.group(1)))
    return out


def compose_config(*args: str, cwd: Path = ROOT, file: Path = COMPOSE):
    return subprocess.run(
        ["docker-compose", "-f", str(file), "config", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin:/usr/local/bin"},  # no PLATOON_* from the caller
    )


@needs_compose
def test_compose_v1_validates_the_file():
    res = compose_config()
    assert res.returncode == 0, res.stderr
    services = compose_config("--services")
    assert set(services.stdout.split()) == SERVICES
    # every platoon service connects to the router service on its client port
    assert res.stdout.count("tcp/router:7447") == 5
    assert "image: eclipse/zenoh" in res.stdout


@needs_compose
def test_compose_v1_rejects_what_it_should(tmp_path):
    """The validator can fail: a top-level name: key (compose v2 only) is refused."""
    bad = tmp_path / "compose.yaml"
    bad.write_text("name: platoon\n" + COMPOSE.read_text())
    (tmp_path / "docker").mkdir()
    res = compose_config(cwd=tmp_path, file=bad)
    assert res.returncode != 0
    assert "name" in (res.stderr + res.stdout)


@needs_compose
def test_compose_output_has_the_same_commands():
    """The commands compose resolves are the ones read from the file here."""
    out = compose_config().stdout
    resolved: dict[str, list[str]] = {}
    service = None
    lines = out.splitlines()
    for i, line in enumerate(lines):
        if re.fullmatch(r"  [A-Za-z0-9_-]+:", line):
            service = line.strip()[:-1]
        if line == "    command:" and service:
            items = []
            for item in lines[i + 1 :]:
                if not item.startswith("    - "):
                    break
                items.append(item[6:].strip().strip("'\""))
            resolved[service] = items
    assert resolved == service_commands()


def _module_parser(module: str):
    """The argparse parser of ``python -m module`` (its __main__ for a package)."""
    spec = importlib.util.find_spec(module)
    assert spec is not None, f"no module {module}"
    if spec.submodule_search_locations is not None:  # a package: python -m runs __main__
        assert importlib.util.find_spec(f"{module}.__main__") is not None, f"{module}.__main__"
        mod = importlib.import_module(f"{module}.__main__")
    else:
        mod = importlib.import_module(module)
    assert hasattr(mod, "build_parser"), f"{module} has no build_parser()"
    return mod.build_parser()


def test_every_service_command_is_accepted_by_its_module():
    commands = service_commands()
    assert set(commands) == SERVICES
    assert commands["router"][0] == "-c"
    for name, argv in commands.items():
        if name == "router":
            continue
        if argv[:2] == ["python", "-m"]:
            parser = _module_parser(argv[2])
            args = argv[3:]
        else:
            assert argv[0] == "platoon", f"{name}: unknown program {argv[0]}"
            parser, args = build_parser(), argv[1:]
        try:
            parser.parse_args(args)
        except SystemExit as exc:
            pytest.fail(f"{name}: {' '.join(argv)} refused by its parser ({exc})")
        assert "--connect" in args and args[args.index("--connect") + 1] == "tcp/router:7447"
        assert args[args.index("--run") + 1] == "compose"
        cred = args[args.index("--credentials") + 1]
        agents = name.startswith("agents-")
        assert cred == ("/secrets" if agents else f"/secrets/{name}.json"), name


def test_the_two_agent_services_cover_every_uav_once():
    commands = service_commands()
    ids = [parse_ids(commands[s][commands[s].index("--ids") + 1]) for s in ("agents-a", "agents-b")]
    assert ids[0] == list(range(1, 13)) and ids[1] == list(range(13, 26))
    assert sorted(ids[0] + ids[1]) == list(range(1, load_scenario("paper").n_uavs + 1))


def test_a_wrong_command_would_be_caught():
    """The check above can fail: a misspelt option is refused by the world's parser."""
    parser = _module_parser("world")
    with pytest.raises(SystemExit):
        parser.parse_args(["--scenario", "paper", "--run", "x", "--conect", "tcp/router:7447"])


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "mtls"])
def test_router_config_loads_in_zenoh(tmp_path, tls):
    out = tmp_path / "secrets"
    argv = ["--run", "compose", "--agents", "25", "--out", str(out)] + (["--tls"] if tls else [])
    assert make_credentials(argv) == 0
    conf = zenoh.Config.from_file(str(out / "zenohd.json5"))  # unknown keys are refused
    assert json.loads(conf.get_json("mode")) == "router"
    proto = "tls" if tls else "tcp"
    assert json.loads(conf.get_json("listen/endpoints")) == [f"{proto}/0.0.0.0:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    users = "/etc/zenoh/secrets/users.txt"
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == users
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert len(acl["subjects"]) == 5 + 25
    if tls:
        assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
        ca = json.loads(conf.get_json("transport/link/tls/root_ca_certificate"))
        assert ca == "/etc/zenoh/secrets/ca.pem" and (out / "ca.pem").is_file()
        assert (out / "agent.25.pem").is_file() and (out / "router.key").stat().st_mode & 0o077 == 0
    mounted = [ln.strip() for ln in COMPOSE.read_text().splitlines() if ":/etc/zenoh/secrets" in ln]
    assert mounted == ["- ./secrets:/etc/zenoh/secrets:ro"]
    assert service_commands()["router"] == ["-c", "/etc/zenoh/secrets/zenohd.json5"]


def test_dockerfile_copies_every_package():
    text = (ROOT / "Dockerfile").read_text()
    for pkg in ("common", "agent", "leader", "world", "tools"):
        assert re.search(rf"^COPY {pkg} \./{pkg}$", text, re.M), pkg
    assert "pip install ." in text

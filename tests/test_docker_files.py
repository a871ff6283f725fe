"""The shipped docker/ files agree with the project they deploy.

No Docker engine runs here, so the images are not built; what can be checked
without one is: the router config is a Zenoh config that really routes, every
command in the compose files names an installed console script and only flags
its ``--help`` lists, the ports, hosts and endpoints of the compose services
match the ground-station config they mount, and that config passes
``gcs config check``.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import threading
import tomllib
from functools import cache
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, wait_for

from gcs.config import ConfigError, load_config
from protocol.mavlink import parse_endpoint
from protocol.session import open_session, session_config

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
BIN = Path(sys.executable).parent
COMPOSE_FILES = ("compose.yaml", "compose.signed.yaml")


def _service_commands(text: str) -> dict[str, list[str]]:
    """``command:`` of every service of a compose file, read without a YAML library.

    The compose files write every command as a flow sequence of double-quoted
    strings (possibly over several lines), which is JSON; anything else fails here.
    """
    commands: dict[str, list[str]] = {}
    lines = text.splitlines()
    in_services = False
    service = None
    i = 0
    while i < len(lines):
        line = lines[i]
        if re.match(r"^\S", line):
            in_services = line.startswith("services:")
        elif in_services and (m := re.match(r"^  ([A-Za-z0-9_-]+):\s*$", line)):
            service = m.group(1)
        elif in_services and service and (m := re.match(r"^    command:\s*(.*)$", line)):
            flow = m.group(1)
            while flow.count("[") > flow.count("]"):
                i += 1
                flow += lines[i]
            try:
                value = json.loads(flow)
            except json.JSONDecodeError as exc:
                raise AssertionError(f"service {service}: command is not a JSON flow list: {flow}") from exc
            assert isinstance(value, list) and all(isinstance(v, str) for v in value), flow
            commands[service] = value
        i += 1
    return commands


@cache
def _help_flags(argv: tuple[str, ...]) -> frozenset[str]:
    """Every ``--flag`` the ``--help`` of ``argv`` (console script plus subcommands) lists."""
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}
    out = subprocess.run([str(BIN / argv[0]), *argv[1:], "--help"], capture_output=True, text=True,
                         timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    return frozenset(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", out.stdout))


def _options(argv: list[str]) -> dict[str, str]:
    """``--flag value`` pairs of a command line (every flag used in the compose files takes a value)."""
    flags = [a for a in argv if a.startswith("--")]
    opts = {a: argv[k + 1] for k, a in enumerate(argv) if a.startswith("--")}
    assert len(opts) == len(flags), f"a flag is repeated in {argv}"
    return opts


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", COMPOSE_FILES)
def test_compose_commands_name_installed_scripts_and_listed_flags(name: str) -> None:
    commands = _service_commands((DOCKER / name).read_text())
    assert commands, f"{name}: no service command found"
    for service, argv in commands.items():
        script = argv[0]
        assert script in ("gcs", "sitl-sim"), f"{name}: {service} runs {script!r}, not a radswarm script"
        assert (BIN / script).exists(), f"{script} is not installed beside {sys.executable}"
        subcommands = tuple(a for a in argv[1:2] if not a.startswith("-"))
        listed = _help_flags((script, *subcommands))
        used = {a for a in argv if a.startswith("--")}
        assert used <= listed, f"{name}: {service} uses {sorted(used - listed)}, not in `{script} --help`"


def test_compose_yaml_parses_as_yaml_and_agrees_with_the_plain_reader() -> None:
    import yaml
    for name in COMPOSE_FILES:
        text = (DOCKER / name).read_text()
        doc = yaml.safe_load(text)
        from_yaml = {s: v["command"] for s, v in doc["services"].items() if "command" in v}
        assert from_yaml == _service_commands(text)


def test_compose_wiring_matches_the_mounted_gcs_config() -> None:
    text = (DOCKER / "compose.yaml").read_text()
    commands = _service_commands(text)
    cfg = load_config(DOCKER / "compose-sim.toml")
    # The stack mounts exactly this file as the ground-station config.
    assert "./compose-sim.toml:/etc/radswarm/gcs.toml:ro" in text
    assert commands["gcs"][:4] == ["gcs", "serve", "--config", "/etc/radswarm/gcs.toml"]
    assert "./zenohd/router.json5:/etc/zenoh/router.json5:ro" in text

    sitl = {s: _options(a) for s, a in commands.items() if a[0] == "sitl-sim"}
    assert len(sitl) == len(cfg.vehicles), "one sitl-sim service per configured vehicle"
    listen_ports = {v.sysid: parse_endpoint(v.endpoint) for v in cfg.vehicles}
    zenoh_hosts = set()
    for service, opts in sitl.items():
        assert opts["--vehicles"] == "1", f"{service}: one vehicle per service, so one can be lost alone"
        sysid = int(opts["--sysid"])
        assert service == f"sitl{sysid}"
        ep = listen_ports[sysid]
        assert ep.kind == "udpin" and ep.host == "0.0.0.0", f"vehicle {sysid}: gcs listens in its container"
        assert int(opts["--base-port"]) + sysid - 1 == ep.port, f"{service} sends where gcs does not listen"
        assert opts["--host"] == "gcs", f"{service} must send its links to the gcs service"
        assert [opts["--zenoh"]] == cfg.zenoh.endpoints
        assert opts["--fleet"] == cfg.fleet
        assert opts["--target-epoch"].startswith("${TARGET_EPOCH"), "every vehicle shares one target epoch"
        # The simulated world and detector are the ones the ground station plans and decides with.
        assert opts["--scenario"] == cfg.world.scenario
        assert float(opts["--source-intensity"]) == cfg.detection.a
        assert float(opts["--background"]) == cfg.detection.beta_cps
        vehicle = next(v for v in cfg.vehicles if v.sysid == sysid)
        assert float(opts["--cross-section"]) == vehicle.cross_section_m2
        zenoh_hosts.add(opts["--zenoh"])
    assert {int(o["--sysid"]) for o in sitl.values()} == set(listen_ports)
    assert len({o["--seed"] for o in sitl.values()}) == 1, "one seed: every process simulates the same target"
    # The Zenoh endpoint names the router service on the port its config listens on.
    router = zenoh.Config.from_file(str(DOCKER / "zenohd" / "router.json5"))
    (listen,) = json.loads(router.get_json("listen/endpoints"))
    assert zenoh_hosts == {f"tcp/zenohd:{listen.rsplit(':', 1)[1]}"}
    assert re.search(r"^  zenohd:\s*$", text, re.M) and re.search(r"^  gcs:\s*$", text, re.M)


def test_signed_overlay_keeps_the_commands_and_adds_the_key() -> None:
    base = _service_commands((DOCKER / "compose.yaml").read_text())
    signed_text = (DOCKER / "compose.signed.yaml").read_text()
    signed = _service_commands(signed_text)
    # gcs reads the key through the signed config, which names it relative to itself.
    assert "./compose-sim-signed.toml:/etc/radswarm/gcs.toml:ro" in signed_text
    assert "./keys/fleet.key:/etc/radswarm/keys/fleet.key:ro" in signed_text
    assert signed_text.count("./keys/fleet.key:/run/secrets/fleet.key:ro") == len(signed)
    assert set(signed) == {s for s, a in base.items() if a[0] == "sitl-sim"}
    for service, argv in signed.items():
        assert argv[:-2] == base[service], f"{service}: the overlay must only add --signing-key"
        assert argv[-2:] == ["--signing-key", "/run/secrets/fleet.key"]
    plain = tomllib.loads((DOCKER / "compose-sim.toml").read_text())
    with_key = tomllib.loads((DOCKER / "compose-sim-signed.toml").read_text())
    assert "signing" not in plain
    assert with_key.pop("signing") == {"key_file": "keys/fleet.key"}
    assert with_key == plain, "compose-sim-signed.toml drifted from compose-sim.toml"


def _config_check(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "gcs"), "config", "check", str(path)], capture_output=True, text=True,
                          timeout=60)


@pytest.mark.timeout(120)
def test_compose_sim_config_passes_gcs_config_check() -> None:
    out = _config_check(DOCKER / "compose-sim.toml")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("OK ")


@pytest.mark.timeout(120)
def test_signed_config_passes_gcs_config_check_with_a_key_beside_it(tmp_path: Path) -> None:
    shutil.copy(DOCKER / "compose-sim-signed.toml", tmp_path / "gcs.toml")
    with pytest.raises(ConfigError, match=r"signing\.key_file"):
        load_config(tmp_path / "gcs.toml")
    (tmp_path / "keys").mkdir()
    (tmp_path / "keys" / "fleet.key").write_text(secrets.token_hex(32) + "\n")
    out = _config_check(tmp_path / "gcs.toml")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "signed" in out.stdout and "unsigned" not in out.stdout


@pytest.mark.timeout(120)
def test_router_config_is_a_zenoh_router_without_scouting_that_routes() -> None:
    cfg = zenoh.Config.from_file(str(DOCKER / "zenohd" / "router.json5"))
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("connect/endpoints")) == []
    # Run it (on a free loopback port instead of 7447) and pass one sample between two clients.
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    got: list[bytes] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.append(sample.payload.to_bytes())

    with (open_session(cfg), open_session(session_config("client", connect=(endpoint,))) as sub,
          open_session(session_config("client", connect=(endpoint,))) as pub):
        sub.declare_subscriber("radswarm/docker-test/**", on_sample)

        def delivered() -> bool:
            pub.put("radswarm/docker-test/ping", b"ping")
            with lock:
                return bool(got)

        wait_for(delivered, 10, interval=0.05, what="a sample through the router config")
    assert got[0] == b"ping"


def test_images_pin_the_zenoh_release_line_the_project_uses() -> None:
    dockerfile = (DOCKER / "zenohd" / "Dockerfile").read_text()
    (version,) = re.findall(r"^ARG ZENOH_VERSION=(\S+)$", dockerfile, re.M)
    assert "FROM eclipse/zenoh:${ZENOH_VERSION}" in dockerfile
    installed = importlib.metadata.version("eclipse-zenoh")
    assert version.split(".")[0] == installed.split(".")[0] == "1", (version, installed)
    assert f"image: radswarm-zenohd:{version}" in (DOCKER / "compose.yaml").read_text()
    project = (DOCKER / "radswarm" / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", project, re.M)
    assert re.search(r"^USER radswarm$", project, re.M), "the project image must not run as root"
    assert not re.search(r"\.key\b|secret|token", project.replace("no key", ""), re.I), \
        "no key material may be copied into the image"
    ignore = [ln for ln in (DOCKER / "radswarm" / "Dockerfile.dockerignore").read_text().splitlines()
              if ln and not ln.startswith("#")]
    assert ignore[0] == "*" and "**/*.key" in ignore, "the build context must admit the sources only"
    admitted = {p[1:].rstrip("/") for p in ignore if p.startswith("!")}
    copies = re.findall(r"^COPY (?!--from)(.+)$", project, re.M)
    copied = {src for line in copies for src in line.split()[:-1]}
    assert copied and copied <= admitted, (copied, admitted)

@pytest.mark.timeout(120)
def test_image_cache_warm_up_step_compiles_the_sitl_and_the_planner(tmp_path: Path) -> None:
    cache = tmp_path / "numba"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    out = subprocess.run([sys.executable, str(DOCKER / "radswarm" / "warm_cache.py")],
                         capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    cached = {p.name.split(".")[0] for p in cache.rglob("*.nbi")}
    assert {"kernels", "navigation", "safety"} <= cached, sorted(cached)

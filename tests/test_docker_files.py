"""The shipped docker/ files agree with the project they deploy.

The images are built and flown by ``docker/rehearse.sh``, minutes of work outside this suite
(docker/README.md); what is checked here, without an engine, is: every command in the compose
files (and in the credentials script) names an installed console script and only flags its
``--help`` lists;
the ports, hosts, endpoints and credentials of the compose services match the
ground-station config they mount; that config passes ``gcs config check`` with
the fleet's certificates beside it; the credentials script issues exactly the
deployment's nodes, once (run here against temporary directories); and the
router configuration ``gcs router-config`` makes from the deployment is a
mutual-TLS router with the fleet's access control that really routes a
vehicle's sample to the ground station and drops another vehicle's forgery; the rehearsal
script passes ``bash -n`` (and shellcheck, where installed), and its compose reader turns the
compose files into the commands, mounts and start order they say.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import secrets
import shlex
import shutil
import socket
import subprocess
import sys
import threading
import tomllib
from functools import cache
from pathlib import Path, PurePosixPath
from typing import Any

import pytest
import yaml
import zenoh
from conftest import free_port, wait_for
from cryptography import x509

from gcs.config import ConfigError, load_config
from protocol.credentials import cert_info, check_node_credentials, init_ca, issue, node_files
from protocol.mavlink import parse_endpoint
from protocol.session import TlsFiles, open_session, session_config
from protocol.topics import FleetKeys

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
BIN = Path(sys.executable).parent
COMPOSE_FILES = ("compose.yaml", "compose.signed.yaml")
SIM_CONFIGS = ("compose-sim.toml", "compose-sim-signed.toml")
SCRIPT = DOCKER / "credentials.sh"
# Paths inside the containers of docker/compose.yaml.
GCS_TOML = PurePosixPath("/etc/radswarm/gcs.toml")
CERTS = PurePosixPath("/etc/radswarm/certs")
CA_DIR = PurePosixPath("/etc/radswarm/ca")
SCRIPT_IN_IMAGE = "/usr/local/lib/radswarm/credentials.sh"
ROUTER_JSON = str(CERTS / "router.json5")
ZENOHD_COMMAND = ["-c", ROUTER_JSON]
CREDENTIALS_COMMAND = ["sh", SCRIPT_IN_IMAGE]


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
def _compose(name: str) -> dict[str, Any]:
    return yaml.safe_load((DOCKER / name).read_text())


def _mounts(service: dict[str, Any]) -> dict[str, str]:
    """Container path -> ``source`` or ``source:mode`` of a service's short-syntax volumes."""
    mounts: dict[str, str] = {}
    for volume in service.get("volumes", []):
        source, target, *mode = volume.split(":")
        assert target not in mounts, f"{target} mounted twice"
        mounts[target] = ":".join([source, *mode])
    return mounts


def _after_credentials(service: dict[str, Any]) -> bool:
    """Whether the service starts only after the credentials service has finished without error."""
    depends = service.get("depends_on", {})
    return isinstance(depends, dict) and depends.get("credentials") == {
        "condition": "service_completed_successfully"}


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


def _script_gcs_commands() -> list[list[str]]:
    """Every ``gcs ...`` command line of credentials.sh, split as the shell would (variables unexpanded)."""
    text = SCRIPT.read_text().replace("\\\n", " ")
    return [shlex.split(ln.strip()) for ln in text.splitlines() if ln.strip().startswith("gcs ")]


def _script_nodes() -> set[str]:
    """The nodes credentials.sh issues a certificate to: its NODES, and the router."""
    text = SCRIPT.read_text()
    (nodes,) = re.findall(r'^NODES="([^"$]*)"$', text, re.M)
    # Both loops (issue, then copy into the shared volume) run over the same list.
    assert text.count("for node in $NODES router; do") == 2, "credentials.sh: the node loops changed"
    issues = [c for c in _script_gcs_commands() if c[1:3] == ["certs", "issue"]]
    assert issues == [["gcs", "certs", "issue", "$CA_DIR", "router", "--host", "zenohd", "--force"],
                      ["gcs", "certs", "issue", "$CA_DIR", "$node", "--force"]], issues
    return {*nodes.split(), "router"}


def _deployment_nodes(path: Path) -> set[str]:
    """The nodes a deployment needs certificates for: its vehicles, the tracker, gcs and the router."""
    raw = tomllib.loads(path.read_text())
    return {"gcs", "tracker", "router", *(f"vehicle-{v['sysid']}" for v in raw["vehicles"])}


def _router_config_argv(config: Path) -> list[str]:
    """credentials.sh's ``gcs router-config`` command, on ``config`` instead of the mounted gcs.toml."""
    (argv,) = [c for c in _script_gcs_commands() if c[1] == "router-config"]
    assert argv[-2:] == [">", "$CERTS_DIR/router.json5.new"], argv
    argv = argv[:-2]
    assert argv[2] == "$CONFIG", argv
    return [str(BIN / "gcs"), argv[1], str(config), *argv[3:]]


def _fleet(path: Path) -> str:
    return tomllib.loads(path.read_text())["fleet"]


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """compose-sim.toml as the containers see /etc/radswarm/gcs.toml: every node's credentials in certs/."""
    root = tmp_path_factory.mktemp("stack")
    shutil.copy(DOCKER / "compose-sim.toml", root / "gcs.toml")
    init_ca(root / "certs", fleet=_fleet(root / "gcs.toml"))
    for node in sorted(_deployment_nodes(root / "gcs.toml")):
        issue(root / "certs", node, hosts=("zenohd",) if node == "router" else ())
    return root


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", COMPOSE_FILES)
def test_compose_commands_name_installed_scripts_and_listed_flags(name: str) -> None:
    commands = _service_commands((DOCKER / name).read_text())
    assert commands, f"{name}: no service command found"
    for service, argv in commands.items():
        if service == "zenohd":
            assert argv == ZENOHD_COMMAND, f"{name}: zenohd must run the generated configuration"
            continue
        if service == "credentials":
            assert argv == CREDENTIALS_COMMAND, f"{name}: credentials must run credentials.sh"
            continue
        script = argv[0]
        assert script in ("gcs", "sitl-sim"), f"{name}: {service} runs {script!r}, not a radswarm script"
        assert (BIN / script).exists(), f"{script} is not installed beside {sys.executable}"
        subcommands = tuple(a for a in argv[1:2] if not a.startswith("-"))
        listed = _help_flags((script, *subcommands))
        used = {a for a in argv if a.startswith("--")}
        assert used <= listed, f"{name}: {service} uses {sorted(used - listed)}, not in `{script} --help`"


@pytest.mark.timeout(120)
def test_credentials_script_is_posix_sh_and_uses_listed_gcs_flags() -> None:
    text = SCRIPT.read_text()
    assert text.startswith("#!/bin/sh\n")
    assert re.search(r"^set -eu$", text, re.M)
    out = subprocess.run(["sh", "-n", str(SCRIPT)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    commands = _script_gcs_commands()
    assert {tuple(c[1:3]) if c[1] == "certs" else (c[1],) for c in commands} == {
        ("certs", "init"), ("certs", "issue"), ("router-config",)}
    for argv in commands:
        subcommands = tuple(argv[1:3] if argv[1] == "certs" else argv[1:2])
        used = {a for a in argv if a.startswith("--")}
        listed = _help_flags(("gcs", *subcommands))
        assert used <= listed, \
            f"credentials.sh uses {sorted(used - listed)}, not in `gcs {' '.join(subcommands)} --help`"
    # Its defaults are the compose mounts.
    defaults = dict(re.findall(r'^(\w+)="\$\{RADSWARM_\w+:-([^}]*)\}"$', text, re.M))
    assert defaults == {"CONFIG": str(GCS_TOML), "CA_DIR": str(CA_DIR), "CERTS_DIR": str(CERTS)}
    assert 'mv "$CERTS_DIR/router.json5.new" "$CERTS_DIR/router.json5"' in text


def test_compose_yaml_parses_as_yaml_and_agrees_with_the_plain_reader() -> None:
    for name in COMPOSE_FILES:
        text = (DOCKER / name).read_text()
        doc = yaml.safe_load(text)
        from_yaml = {s: v["command"] for s, v in doc["services"].items() if "command" in v}
        assert from_yaml == _service_commands(text)


def test_compose_wiring_matches_the_mounted_gcs_config(stack: Path) -> None:
    text = (DOCKER / "compose.yaml").read_text()
    commands = _service_commands(text)
    services = _compose("compose.yaml")["services"]
    cfg = load_config(stack / "gcs.toml")
    raw_zenoh = tomllib.loads((DOCKER / "compose-sim.toml").read_text())["zenoh"]
    # The stack mounts exactly this file as the ground-station config.
    gcs = _mounts(services["gcs"])
    assert gcs[str(GCS_TOML)] == "./compose-sim.toml:ro"
    assert commands["gcs"][:4] == ["gcs", "serve", "--config", str(GCS_TOML)]

    # Mutual TLS: the config names the credentials volume, relative to where it is mounted.
    assert "insecure" not in raw_zenoh, "the stack runs on mutual TLS; no plain-endpoint stopgap"
    assert cfg.zenoh.endpoints == ["tls/zenohd:7447"]
    assert {k: GCS_TOML.parent / raw_zenoh[k] for k in ("ca", "cert", "key")} == {
        "ca": CERTS / "ca.pem", "cert": CERTS / "gcs.pem", "key": CERTS / "gcs.key"}
    assert gcs[str(CERTS)] == "fleet-certs:ro"
    assert cfg.zenoh_certificate is not None and cfg.zenoh_certificate.common_name == "gcs"

    # The credentials service fills the volumes every other service reads; the CA's own volume
    # is mounted there only.
    creds = _mounts(services["credentials"])
    assert creds == {SCRIPT_IN_IMAGE: "./credentials.sh:ro", str(GCS_TOML): "./compose-sim.toml:ro",
                     str(CA_DIR): "fleet-ca", str(CERTS): "fleet-certs"}
    assert "restart" not in services["credentials"], "a one-shot service"
    assert [s for s, v in services.items() if any(m.startswith("fleet-ca") for m in _mounts(v).values())] \
        == ["credentials"]
    assert set(_compose("compose.yaml")["volumes"]) >= {"fleet-ca", "fleet-certs"}
    for service in ("zenohd", "gcs", "sitl1", "sitl2", "sitl3"):
        assert _after_credentials(services[service]), f"{service} must wait for the credentials"
    zenohd = services["zenohd"]
    assert _mounts(zenohd) == {str(CERTS): "fleet-certs:ro"}, "the generated file names its TLS files there"
    assert zenohd["command"] == ZENOHD_COMMAND
    # TLS for the fleet on 7447 (every interface); the plain read-only port on the host's loopback.
    assert zenohd["ports"] == ["7447:7447/tcp", "127.0.0.1:7448:7448/tcp"]

    sitl = {s: _options(a) for s, a in commands.items() if a[0] == "sitl-sim"}
    assert len(sitl) == len(cfg.vehicles), "one sitl-sim service per configured vehicle"
    listen_ports = {v.sysid: parse_endpoint(v.endpoint) for v in cfg.vehicles}
    for service, opts in sitl.items():
        assert opts["--vehicles"] == "1", f"{service}: one vehicle per service, so one can be lost alone"
        sysid = int(opts["--sysid"])
        assert service == f"sitl{sysid}"
        ep = listen_ports[sysid]
        assert ep.kind == "udpin" and ep.host == "0.0.0.0", f"vehicle {sysid}: gcs listens in its container"
        assert int(opts["--base-port"]) + sysid - 1 == ep.port, f"{service} sends where gcs does not listen"
        assert opts["--host"] == "gcs", f"{service} must send its links to the gcs service"
        assert [opts["--zenoh"]] == cfg.zenoh.endpoints
        assert opts["--zenoh-certs"] == str(CERTS)
        assert _mounts(services[service])[str(CERTS)] == "fleet-certs:ro"
        assert opts["--fleet"] == cfg.fleet
        assert opts["--target-epoch"].startswith("${TARGET_EPOCH"), "every vehicle shares one target epoch"
        # The simulated world and detector are the ones the ground station plans and decides with.
        assert opts["--scenario"] == cfg.world.scenario
        assert float(opts["--source-intensity"]) == cfg.detection.a
        assert float(opts["--background"]) == cfg.detection.beta_cps
        vehicle = next(v for v in cfg.vehicles if v.sysid == sysid)
        assert float(opts["--cross-section"]) == vehicle.cross_section_m2
    assert {int(o["--sysid"]) for o in sitl.values()} == set(listen_ports)
    assert len({o["--seed"] for o in sitl.values()}) == 1, "one seed: every process simulates the same target"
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
    # The credentials and the router are compose.yaml's (made from compose-sim.toml, whose team
    # is the signed config's); the overlay's volumes add to compose.yaml's and leave the certs alone.
    overlay = _compose("compose.signed.yaml")["services"]
    assert set(overlay) == {"gcs", *signed}
    assert all(str(CERTS) not in _mounts(s) for s in overlay.values())
    plain = tomllib.loads((DOCKER / "compose-sim.toml").read_text())
    with_key = tomllib.loads((DOCKER / "compose-sim-signed.toml").read_text())
    assert "signing" not in plain
    assert with_key.pop("signing") == {"key_file": "keys/fleet.key"}
    assert with_key == plain, "compose-sim-signed.toml drifted from compose-sim.toml"


def _config_check(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "gcs"), "config", "check", str(path)], capture_output=True, text=True,
                          timeout=60)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", SIM_CONFIGS)
def test_compose_sim_configs_pass_gcs_config_check_with_certificates_beside_them(
        name: str, tmp_path: Path) -> None:
    shutil.copy(DOCKER / name, tmp_path / "gcs.toml")
    with pytest.raises(ConfigError, match=r"zenoh\.ca"):
        load_config(tmp_path / "gcs.toml")
    init_ca(tmp_path / "certs", fleet=_fleet(tmp_path / "gcs.toml"))
    issue(tmp_path / "certs", "gcs")
    signed = "signing" in tomllib.loads((tmp_path / "gcs.toml").read_text())
    if signed:
        with pytest.raises(ConfigError, match=r"signing\.key_file"):
            load_config(tmp_path / "gcs.toml")
        (tmp_path / "keys").mkdir()
        (tmp_path / "keys" / "fleet.key").write_text(secrets.token_hex(32) + "\n")
    out = _config_check(tmp_path / "gcs.toml")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("OK ")
    assert "zenoh mutual TLS (certificate 'gcs' of 'default fleet CA'" in out.stdout
    assert "zenoh.insecure" not in out.stderr
    assert ("unsigned" not in out.stdout) if signed else ("links unsigned" in out.stdout)


@pytest.mark.timeout(60)
def test_credentials_script_issues_the_deployment_team_once_and_writes_the_router_config(
        tmp_path: Path) -> None:
    nodes = _deployment_nodes(DOCKER / "compose-sim.toml")
    assert _script_nodes() == nodes, "credentials.sh issues other nodes than compose-sim.toml's team"
    # Run it as the credentials service would, on directories here (its defaults are the mounts).
    shutil.copy(DOCKER / "compose-sim.toml", tmp_path / "gcs.toml")
    ca_dir, certs = tmp_path / "ca", tmp_path / "certs"
    ca_dir.mkdir(mode=0o700)
    certs.mkdir(mode=0o700)
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
           "RADSWARM_CONFIG": str(tmp_path / "gcs.toml"), "RADSWARM_CA_DIR": str(ca_dir),
           "RADSWARM_CERTS_DIR": str(certs)}

    def run() -> None:
        out = subprocess.run(["sh", str(SCRIPT)], capture_output=True, text=True, timeout=60, env=env)
        assert out.returncode == 0, out.stdout + out.stderr

    run()
    assert {p.stem for p in certs.glob("*.pem")} == nodes | {"ca"}
    assert {p.stem for p in certs.glob("*.key")} == nodes, "the shared volume never holds the CA's key"
    assert (ca_dir / "ca.key").exists()
    for node in nodes:
        assert check_node_credentials(node_files(certs, node)).common_name == node
    router = x509.load_pem_x509_certificate((certs / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "zenohd" in san.get_values_for_type(x509.DNSName), "clients verify the router as zenohd"
    assert load_config(tmp_path / "gcs.toml").zenoh_certificate is not None
    router_json = (certs / "router.json5").read_text()
    zenoh.Config.from_json5(router_json)
    assert json.loads(router_json)["transport"]["link"]["tls"]["listen_certificate"] == str(
        (certs / "router.pem").resolve())
    before = {p.name: cert_info(p).fingerprint for p in certs.glob("*.pem")}

    run()  # a restart of the stack: the same identities, the router config made again
    assert {p.name: cert_info(p).fingerprint for p in certs.glob("*.pem")} == before
    assert sorted(p.name for p in certs.iterdir() if p.suffix not in (".pem", ".key")) == ["router.json5"]


@pytest.mark.timeout(60)
def test_generated_router_config_is_the_fleet_router_and_enforces_its_access_control(stack: Path) -> None:
    out = subprocess.run(_router_config_argv(stack / "gcs.toml"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    config = json.loads(out.stdout)
    zenoh.Config.from_json5(out.stdout)
    assert config["mode"] == "router"
    assert config["listen"]["endpoints"] == ["tls/0.0.0.0:7447", "tcp/0.0.0.0:7448"]
    assert config["scouting"]["multicast"]["enabled"] is False
    assert config["connect"]["endpoints"] == []
    certs = (stack / "certs").resolve()
    tls = config["transport"]["link"]["tls"]
    assert tls == {"root_ca_certificate": str(certs / "ca.pem"),
                   "listen_certificate": str(certs / "router.pem"),
                   "listen_private_key": str(certs / "router.key"), "enable_mtls": True,
                   "verify_name_on_connect": True}
    acl = config["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    names = sorted(n for s in acl["subjects"] for n in s.get("cert_common_names", []))
    assert names == ["gcs", "tracker", "vehicle-1", "vehicle-2", "vehicle-3"]
    assert [s["interfaces"] for s in acl["subjects"] if "interfaces" in s] == [["eth0"]]
    # The compose endpoint and published ports are the ones it listens on.
    assert {ep.rsplit(":", 1)[1] for ep in config["listen"]["endpoints"]} == {
        p.split(":")[-1].split("/")[0] for p in _compose("compose.yaml")["services"]["zenohd"]["ports"]}

    # Run it on free loopback ports: vehicle-1's sample reaches gcs over mutual TLS, vehicle-2's
    # put on vehicle-1's counts does not.
    tls_port, plain_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    config["listen"]["endpoints"] = [f"tls/127.0.0.1:{tls_port}", f"tcp/127.0.0.1:{plain_port}"]
    keys = FleetKeys(_fleet(stack / "gcs.toml"))
    got: list[bytes] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.append(sample.payload.to_bytes())

    def arrived(payload: bytes) -> bool:
        with lock:
            return payload in got

    def client(node: str) -> zenoh.Session:
        f = node_files(stack / "certs", node)
        return open_session(session_config("client", connect=(f"tls/localhost:{tls_port}",),
                                           tls=TlsFiles(str(f.ca), str(f.cert), str(f.key))))

    with (open_session(zenoh.Config.from_json5(json.dumps(config))), client("gcs") as gcs,
          client("vehicle-1") as vehicle1):
        gcs.declare_subscriber(keys.everything, on_sample)

        def delivered() -> bool:
            vehicle1.put(keys.counts(1), b"vehicle-1 first")
            return arrived(b"vehicle-1 first")

        wait_for(delivered, 10, interval=0.05, what="vehicle-1's sample at gcs through the generated router")
        with client("vehicle-2") as vehicle2:
            vehicle2.put(keys.counts(2), b"vehicle-2 own")
            vehicle2.put(keys.counts(1), b"vehicle-2 forged")
            # Answered once the router has handled (forwarded or dropped) both puts before it.
            list(vehicle2.liveliness().get(keys.alive(), timeout=5.0))
        vehicle1.put(keys.counts(1), b"vehicle-1 sentinel")
        wait_for(lambda: arrived(b"vehicle-1 sentinel"), 10, what="vehicle-1's sentinel")
        wait_for(lambda: arrived(b"vehicle-2 own"), 10, what="vehicle-2's own counts")
    assert not arrived(b"vehicle-2 forged"), "the router forwarded vehicle-2's put on vehicle-1's counts"


def test_images_pin_the_zenoh_release_line_the_project_uses() -> None:
    dockerfile = (DOCKER / "zenohd" / "Dockerfile").read_text()
    (version,) = re.findall(r"^ARG ZENOH_VERSION=(\S+)$", dockerfile, re.M)
    assert "FROM eclipse/zenoh:${ZENOH_VERSION}" in dockerfile
    installed = importlib.metadata.version("eclipse-zenoh")
    assert version.split(".")[0] == installed.split(".")[0] == "1", (version, installed)
    assert f"image: radswarm-zenohd:{version}" in (DOCKER / "compose.yaml").read_text()
    # No router configuration is baked in: the image runs the generated one, mounted.
    assert re.findall(r"^CMD (.+)$", dockerfile, re.M) == [json.dumps(ZENOHD_COMMAND)]
    assert not re.search(r"^(COPY|ADD) ", dockerfile, re.M)
    assert not (DOCKER / "zenohd" / "router.json5").exists(), "a hand-written router config has no ACL"
    project = (DOCKER / "radswarm" / "Dockerfile").read_text()
    # The base is a build argument (docker/rehearse.sh passes a local one); the field's is the default.
    assert re.findall(r"^ARG BASE=(\S+)$", project, re.M) == ["python:3.11-slim"]
    assert re.findall(r"^FROM (\S+)", project, re.M) == ["${BASE}", "${BASE}"]
    assert project.index("ARG BASE=") < project.index("FROM ")
    assert re.search(r"^USER radswarm$", project, re.M), "the project image must not run as root"
    assert not re.search(r"\.key\b|secret|token", project.replace("no key", ""), re.I), \
        "no key material may be copied into the image"
    # Every named volume of the stack mounts on a directory the image's user owns (an empty
    # volume takes its mount point's owner), so the credentials service can write without root.
    services = _compose("compose.yaml")["services"]
    volume_targets = {t for s in services.values() if s.get("image", "").startswith("radswarm:")
                      for t, src in _mounts(s).items() if not src.startswith(".")}
    assert volume_targets == {str(CA_DIR), str(CERTS), "/var/lib/radswarm"}
    (mkdir,) = re.findall(r"mkdir -p ([^\n&\\]+)", project)
    (chown,) = re.findall(r"chown radswarm:radswarm ([^\n&\\]+)", project)
    assert volume_targets <= set(mkdir.split()) and volume_targets <= set(chown.split())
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


REHEARSE = DOCKER / "rehearse.sh"
REHEARSE_PLAN = DOCKER / "rehearse_plan.py"


def _rehearse_constant(name: str) -> str:
    (value,) = re.findall(rf'^{name}="([^"$]*)"$', REHEARSE.read_text(), re.M)
    return value


def test_rehearse_script_is_strict_bash_and_passes_its_checkers() -> None:
    text = REHEARSE.read_text()
    assert text.startswith("#!/usr/bin/env bash\n")
    assert re.search(r"^set -euo pipefail$", text, re.M)
    assert os.access(REHEARSE, os.X_OK), "docker/rehearse.sh must be executable"
    out = subprocess.run(["bash", "-n", str(REHEARSE)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    # Every exit code the header documents is one the script uses, and the other way round.
    header = text.split("set -euo")[0].split("Exit codes:")[1]
    documented = {int(c) for c in re.findall(r"(\d) [a-z]", header)}
    used = {int(c) for c in re.findall(r"\bdie (\d)\b", text)} | {0}
    assert documented == used, (documented, used)
    if shutil.which("shellcheck") is None:
        pytest.skip("shellcheck is not installed (Debian: apt-get install shellcheck)")
    out = subprocess.run(["shellcheck", "--severity=info", str(REHEARSE)], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


def test_rehearsal_strengthens_the_source_of_both_configs_and_every_vehicle_alike() -> None:
    paper, hot = _rehearse_constant("PAPER_A"), _rehearse_constant("HOT_A")
    assert float(_rehearse_constant("HOT_INTENSITY")) == float(hot) > float(paper)
    for name in SIM_CONFIGS:
        text = (DOCKER / name).read_text()
        assert re.findall(r"^a = (\S+)$", text, re.M) == [paper], f"{name}: rehearse.sh edits this line"
    for argv in _service_commands((DOCKER / "compose.yaml").read_text()).values():
        if argv[0] == "sitl-sim":
            assert float(argv[argv.index("--source-intensity") + 1]) == float(paper)


def _plan(files: tuple[str, ...], local: tuple[str, ...]) -> list[tuple[str, str, list[str]]]:
    argv = [sys.executable, str(REHEARSE_PLAN), *(str(DOCKER / f) for f in files), "--prefix", "p",
            "--bind-dir", "/host/docker", "--files-dir", "/run-files", "--env", "TARGET_EPOCH=1700000000",
            "--source-intensity", "68000.0", "--image", "localhost/radswarm:latest"]
    for f in local:
        argv += ["--local-file", f]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    rows = []
    for line in out.stdout.splitlines():
        name, kind, args = line.split("\t")
        rows.append((name, kind, shlex.split(args)))
    return rows


def _run_parts(args: list[str]) -> tuple[dict[str, list[str]], list[str]]:
    """``podman run`` options (flag -> values) and the command after the image."""
    image = args.index("localhost/radswarm:latest")
    opts: dict[str, list[str]] = {}
    k = 0
    while k < image:
        if args[k] == "--init":
            opts.setdefault("--init", [])
            k += 1
        else:
            opts.setdefault(args[k], []).append(args[k + 1])
            k += 2
    return opts, args[image + 1:]


@pytest.mark.parametrize("signed", [False, True], ids=["plain", "signed"])
def test_rehearse_plan_runs_the_compose_services_in_their_start_order(signed: bool) -> None:
    files = ("compose.yaml", "compose.signed.yaml") if signed else ("compose.yaml",)
    local = ("compose-sim.toml", "compose-sim-signed.toml", *(("keys/fleet.key",) if signed else ()))
    rows = _plan(files, local)
    services = {**_compose("compose.yaml")["services"]}
    commands = _service_commands((DOCKER / "compose.yaml").read_text())
    if signed:
        commands |= _service_commands((DOCKER / "compose.signed.yaml").read_text())
    names = [r[0] for r in rows]
    assert sorted(names) == sorted(services)
    for name, svc in services.items():   # every service after what it depends on
        assert all(names.index(dep) < names.index(name) for dep in svc.get("depends_on", {})), names
    assert {n: k for n, k, _ in rows} == {n: "once" if n == "credentials" else "service" for n in names}
    config = "/run-files/compose-sim-signed.toml" if signed else "/run-files/compose-sim.toml"
    for name, _, args in rows:
        opts, command = _run_parts(args)
        assert opts["--name"] == [f"p-{name}"] and opts["--network"] == ["p"]
        assert opts["--network-alias"] == [name], "the compose host names (gcs, zenohd) resolve"
        assert "--init" in opts and opts["--stop-signal"] == ["SIGINT"], name
        assert not {"-p", "--publish"} & set(opts), "the rehearsal publishes nothing on the host"
        mounts = {v.split(":")[1]: v for v in opts["--volume"]}
        if name == "zenohd":
            # The official image is not pullable here: gcs router, on credentials.sh's ports and interface.
            (script_argv,) = [c for c in _script_gcs_commands() if c[1] == "router-config"]
            listen = script_argv[3:script_argv.index(">")]
            assert command == ["gcs", "router", str(GCS_TOML), *listen]
            # The file credentials.sh makes the router's configuration from, in both variants.
            assert mounts[str(GCS_TOML)] == f"/run-files/compose-sim.toml:{GCS_TOML}:ro"
            assert mounts[str(CERTS)] == f"p-fleet-certs:{CERTS}:ro"
            continue
        expected = [a.replace("${TARGET_EPOCH:?export TARGET_EPOCH (Unix seconds) for every vehicle}",
                              "1700000000") for a in commands[name]]
        if "--source-intensity" in expected:
            expected[expected.index("--source-intensity") + 1] = "68000.0"
        assert command == expected, name
        # Compose's merge: an overlay's volume replaces the one at the same target.
        overlay = _compose("compose.signed.yaml")["services"].get(name, {}) if signed else {}
        compose_sources = {v.split(":")[1]: v.split(":")[0]
                           for v in (*services[name].get("volumes", []), *overlay.get("volumes", []))}
        assert set(mounts) == set(compose_sources), name
        for target, volume in mounts.items():
            source = volume.split(":")[0]
            compose_source = compose_sources[target]
            if compose_source.startswith("./"):
                rel = compose_source[2:]
                expected_source = f"/run-files/{rel}" if rel in local else f"/host/docker/{rel}"
                assert source == expected_source, (name, volume)
            else:
                assert source == f"p-{compose_source}", (name, volume)
        if name == "gcs":
            assert mounts[str(GCS_TOML)] == f"{config}:{GCS_TOML}:ro"
            if signed:
                assert mounts["/etc/radswarm/keys/fleet.key"].startswith("/run-files/keys/fleet.key:")

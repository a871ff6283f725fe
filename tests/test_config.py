"""Deployment configuration: every invalid file gives one message naming its key and exit code 2;
valid files load with defaults, resolved paths and a redacted key."""

from __future__ import annotations

import secrets
import subprocess
import sys
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from gcs.cli import app
from gcs.config import (
    DEADLINE_WARN_MARGIN,
    ConfigError,
    DeploymentConfig,
    estimate_earliest_deadline,
    load_config,
    parse_config,
)
from gcs.core.detection import earliest_feasible_deadline, mu_of_distance
from protocol.credentials import init_ca, issue

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

runner = CliRunner()


def vehicles(*rows: tuple[object, object]) -> str:
    """[[vehicles]] tables from (sysid, endpoint) rows, written as TOML literals."""
    return "".join(f"[[vehicles]]\nsysid = {s}\nendpoint = {e}\n\n" for s, e in rows)


THREE = vehicles((1, '"udpin:127.0.0.1:14541"'), (2, '"udpin:127.0.0.1:14542"'),
                 (3, '"udpin:127.0.0.1:14543"'))

SECTIONS = {
    "top": 'fleet = "default"\non_decision = "land"\n',
    "vehicles": THREE,
    "detection": "[detection]\nbeta_cps = 0.00583\na = 1.7e4\nalpha = 1e-3\ndeadline_s = 50.0\n"
                 "sequential = true\n",
    "safety": "[safety]\nd1_m = 1.5\nd2_m = 0.5\nh_m = 0.5\nv_max_m_s = 3.0\nmin_altitude_m = 0.3\n"
              "link_loss_s = 3.5\n",
    "world": '[world]\nscenario = "paper"\n',
    "planner": "[planner]\nkappa = 50.0\nlam = 1e16\nlam_sq = 4e5\nk_phi = 1.0\n",
    "zenoh": '[zenoh]\nmode = "client"\nendpoints = ["tcp/127.0.0.1:7447"]\n',
    "signing": "",
    "rates": "[rates]\nloop_hz = 100.0\nsetpoint_hz = 100.0\n",
}


def config_text(**overrides: str) -> str:
    """A valid deployment file with some sections replaced (top-level keys first, as TOML requires)."""
    parts = {**SECTIONS, **overrides}
    return "\n".join(parts[k] for k in SECTIONS) + "".join(
        v for k, v in overrides.items() if k not in SECTIONS)


@dataclass(frozen=True)
class Bad:
    """An invalid file: the key its message must name and a fragment of the rule."""

    id: str
    key: str
    rule: str
    text: str
    files: dict[str, bytes] = field(default_factory=dict)


def sec(name: str, body: str) -> str:
    return f"[{name}]\n{body}\n"


def edit(name: str, body: str) -> str:
    """A valid file whose section ``name`` holds only ``body`` (its other keys take their defaults)."""
    return config_text(**{name: sec(name, body)})


BAD = [
    Bad("toml-syntax", "<toml>", "not valid TOML", config_text(top='fleet = "default\n')),
    Bad("toml-duplicate-key", "<toml>", "not valid TOML",
        config_text(top='fleet = "a"\nfleet = "b"\n')),
    Bad("unknown-top-key", "flet", "unknown key", config_text(top='flet = "x"\n')),
    Bad("unknown-section", "radio", "unknown key", config_text() + '\n[radio]\nbaud = 57600\n'),
    Bad("unknown-section-key", "safety.d3_m", "unknown key",
        config_text(safety=SECTIONS["safety"] + "d3_m = 1.0\n")),
    Bad("unknown-vehicle-key", "vehicles[1].sysId", "unknown key",
        config_text(vehicles=THREE.replace("sysid = 2\n", "sysid = 2\nsysId = 2\n"))),
    Bad("vehicles-missing", "vehicles", "required", config_text(vehicles="")),
    Bad("vehicles-empty", "vehicles", "at least one vehicle",
        config_text(top='fleet = "default"\nvehicles = []\n', vehicles="")),
    Bad("vehicles-not-array", "vehicles", "[[vehicles]]",
        config_text(vehicles='[vehicles]\nsysid = 1\nendpoint = "udpin:127.0.0.1:14541"\n')),
    Bad("vehicle-sysid-missing", "vehicles[0].sysid", "required",
        config_text(vehicles='[[vehicles]]\nendpoint = "udpin:127.0.0.1:14541"\n')),
    Bad("sysid-zero", "vehicles[0].sysid", ">= 1", config_text(vehicles=vehicles((0, '"udp:1.2.3.4:5"')))),
    Bad("sysid-256", "vehicles[0].sysid", "<= 255",
        config_text(vehicles=vehicles((256, '"udpin:127.0.0.1:14541"')))),
    Bad("sysid-string", "vehicles[0].sysid", "int",
        config_text(vehicles=vehicles(('"1"', '"udpin:127.0.0.1:14541"')))),
    Bad("sysid-float", "vehicles[0].sysid", "int",
        config_text(vehicles=vehicles((1.0, '"udpin:127.0.0.1:14541"')))),
    Bad("sysid-duplicate", "vehicles[2].sysid", "unique",
        config_text(vehicles=vehicles((1, '"udpin:127.0.0.1:14541"'), (2, '"udpin:127.0.0.1:14542"'),
                                      (1, '"udpin:127.0.0.1:14543"')))),
    Bad("endpoint-mavsdk-form", "vehicles[1].endpoint", "does not parse",
        config_text(vehicles=vehicles((1, '"udpin:127.0.0.1:14541"'), (2, '"udp://127.0.0.1:14542"')))),
    Bad("endpoint-serial", "vehicles[0].endpoint", "does not parse",
        config_text(vehicles=vehicles((1, '"/dev/ttyUSB0"')))),
    Bad("endpoint-port", "vehicles[0].endpoint", "outside 1..65535",
        config_text(vehicles=vehicles((1, '"udpin:0.0.0.0:70000"')))),
    Bad("endpoint-type", "vehicles[0].endpoint", "str",
        config_text(vehicles=vehicles((1, 14541)))),
    Bad("endpoint-shared-stream", "vehicles[1].endpoint", "only udpin and udpout endpoints can be shared",
        config_text(vehicles=vehicles((1, '"tcp:10.0.0.5:5760"'), (2, '"tcp:10.0.0.5:5760"')))),
    Bad("endpoint-same-listen-port", "vehicles[1].endpoint", "in another form",
        config_text(vehicles=vehicles((1, '"udpin:0.0.0.0:14550"'), (2, '"udp:127.0.0.1:14550"')))),
    Bad("endpoint-shared-alias", "vehicles[2].endpoint", "must give it as the same text",
        config_text(vehicles=vehicles((1, '"udpin:127.0.0.1:14550"'), (2, '"udpin:127.0.0.1:14550"'),
                                      (3, '"udp:127.0.0.1:14550"')))),
    Bad("endpoint-loopback-forms", "vehicles[1].endpoint", "in another form",
        config_text(vehicles=vehicles((1, '"udpout:localhost:14550"'), (2, '"udpout:127.0.0.1:14550"')))),
    Bad("endpoint-listen-and-send-one-port", "vehicles[1].endpoint", "both listen on and send to",
        config_text(vehicles=vehicles((1, '"udpin:0.0.0.0:14550"'), (2, '"udpout:127.0.0.1:14550"')))),
    Bad("cross-section-negative", "vehicles[0].cross_section_m2", "> 0",
        config_text(vehicles=vehicles((1, '"udpin:127.0.0.1:14541"')) + "cross_section_m2 = -1e-6\n")),
    Bad("fleet-not-key-chunk", "fleet", "key chunk", config_text(top='fleet = "team/a"\n')),
    Bad("fleet-empty", "fleet", "key chunk", config_text(top='fleet = ""\n')),
    Bad("on-decision-choice", "on_decision", "'hold', 'land'", config_text(top='on_decision = "loiter"\n')),
    Bad("beta-zero", "detection.beta_cps", "> 0",
        edit("detection", "beta_cps = 0.0")),
    Bad("alpha-one", "detection.alpha", "< 1.0", edit("detection", "alpha = 1.0")),
    Bad("rule-choice", "detection.rule", "Invalid enum value", edit("detection", 'rule = "bayes"')),
    Bad("rule-contradicts-sequential", "detection.rule", "contradicts sequential = false",
        edit("detection", 'sequential = false\nrule = "sequential"')),
    Bad("exact-rho-zero", "detection.exact_rho", "> 0", edit("detection", "exact_rho = 0.0")),
    Bad("exact-rho-large", "detection.exact_rho", "<= 100", edit("detection", "exact_rho = 1e3")),
    Bad("alpha-negative", "detection.alpha", "> 0", edit("detection", "alpha = -0.1")),
    Bad("deadline-string", "detection.deadline_s", "float",
        edit("detection", 'deadline_s = "50"')),
    Bad("deadline-nan", "detection.deadline_s", "> 0", edit("detection", "deadline_s = nan")),
    Bad("deadline-inf", "detection.deadline_s", "<= 3600",
        edit("detection", "deadline_s = inf")),
    Bad("deadline-infeasible", "detection.deadline_s", "earliest feasible deadline",
        edit("detection", "deadline_s = 5.0")),
    Bad("deadline-infeasible-far", "detection.deadline_s", "earliest feasible deadline",
        config_text(detection=sec("detection", "deadline_s = 50.0\na = 1.0"),
                    vehicles=vehicles((1, '"udpin:127.0.0.1:14541"')))),
    Bad("sequential-string", "detection.sequential", "bool",
        edit("detection", 'sequential = "yes"')),
    Bad("d2-not-below-d1", "safety.d2_m", "d2 < d1", edit("safety", "d1_m = 1.0\nd2_m = 1.0")),
    Bad("h-negative", "safety.h_m", ">= 0", edit("safety", "h_m = -0.5")),
    Bad("vmax-zero", "safety.v_max_m_s", "> 0", edit("safety", "v_max_m_s = 0")),
    Bad("link-loss-short", "safety.link_loss_s", "> 1.0", edit("safety", "link_loss_s = 0.5")),
    Bad("altitude-above-ceiling", "safety.min_altitude_m", "geofence ceiling",
        edit("safety", "min_altitude_m = 12.0")),
    Bad("safety-not-table", "safety", "object",
        config_text(top='fleet = "default"\nsafety = 3\n', safety="")),
    Bad("scenario-unknown", "world.scenario", "unknown scenario",
        edit("world", 'scenario = "moon"')),
    Bad("scenario-file-missing", "world.scenario", "cannot be read",
        edit("world", 'scenario = "worlds/none.toml"')),
    Bad("scenario-file-invalid", "world.scenario", "min must be below max",
        edit("world", 'scenario = "worlds/flat.toml"'),
        {"worlds/flat.toml": b"[workspace]\nmin = [0.0, 0.0, 0.0]\nmax = [10.0, 10.0, 0.0]\n"
                             b"[target]\nwaypoints = [[0.0, 1.0, 1.0], [1.0, 2.0, 2.0]]\n"}),
    Bad("kappa-below-one", "planner.kappa", ">= 1.0", edit("planner", "kappa = 0.5")),
    Bad("kphi-negative", "planner.k_phi", "> 0", edit("planner", "k_phi = -1.0")),
    Bad("formation-frame-choice", "planner.formation_frame", "Invalid enum value",
        edit("planner", 'formation_frame = "body"')),
    Bad("window-opens-choice", "planner.window_opens", "Invalid enum value",
        edit("planner", 'window_opens = "deadline"')),
    Bad("formation-qp-choice", "planner.formation_qp", "Invalid enum value",
        edit("planner", 'formation_qp = "simplex"')),
    Bad("target-filter-negative", "planner.target_filter_s", ">= 0.0",
        edit("planner", "target_filter_s = -0.1")),
    Bad("formation-tolerance-zero", "planner.formation_tolerance_m", "> 0.0",
        edit("planner", "formation_tolerance_m = 0.0")),
    Bad("max-approach-zero", "planner.max_approach_s", "> 0.0", edit("planner", "max_approach_s = 0.0")),
    Bad("earn-margin-type", "safety.earn_margin", "bool", edit("safety", 'earn_margin = "yes"')),
    Bad("min-margin-negative", "safety.min_tracking_margin_m", ">= 0.0",
        edit("safety", "min_tracking_margin_m = -0.01")),
    Bad("min-margin-above-margin", "safety.min_tracking_margin_m", "at most tracking_margin_m",
        edit("safety", "tracking_margin_m = 0.05\nmin_tracking_margin_m = 0.1")),
    Bad("zenoh-mode", "zenoh.mode", "'client', 'peer'", edit("zenoh", 'mode = "router"')),
    Bad("zenoh-endpoint-no-proto", "zenoh.endpoints[0]", "does not parse",
        edit("zenoh", 'endpoints = ["127.0.0.1:7447"]')),
    Bad("zenoh-endpoint-port", "zenoh.endpoints[1]", "1..65535",
        edit("zenoh", 'endpoints = ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:99999"]')),
    Bad("zenoh-endpoint-no-port", "zenoh.endpoints[0]", "PROTO/HOST:PORT",
        edit("zenoh", 'endpoints = ["tcp/127.0.0.1"]')),
    Bad("zenoh-endpoints-empty", "zenoh.endpoints", "at least one",
        edit("zenoh", "endpoints = []")),
    Bad("key-file-missing", "signing.key_file", "does not exist",
        edit("signing", 'key_file = "keys/fleet.key"')),
    Bad("key-file-short", "signing.key_file", "expected 32 raw bytes",
        edit("signing", 'key_file = "keys/fleet.key"'), {"keys/fleet.key": b"\x01" * 31}),
    Bad("key-file-not-hex", "signing.key_file", "64 hexadecimal",
        edit("signing", 'key_file = "keys/fleet.key"'), {"keys/fleet.key": b"zz" * 32}),
    Bad("key-file-type", "signing.key_file", "str", edit("signing", "key_file = 42")),
    Bad("setpoint-rate-low", "rates.setpoint_hz", "> 2.0", edit("rates", "setpoint_hz = 1.0")),
    Bad("telemetry-rate-low", "rates.telemetry_hz", ">= 1.0", edit("rates", "telemetry_hz = 0.5")),
    Bad("setpoint-above-loop", "rates.setpoint_hz", "rates.loop_hz",
        edit("rates", "loop_hz = 50.0\nsetpoint_hz = 100.0")),
    Bad("loop-rate-zero", "rates.loop_hz", "> 0", edit("rates", "loop_hz = 0.0")),
    Bad("rt-priority-above-99", "rates.loop_realtime_priority", "<= 99",
        edit("rates", "loop_realtime_priority = 100")),
    Bad("rt-priority-negative", "rates.loop_realtime_priority", ">= 0",
        edit("rates", "loop_realtime_priority = -1")),
    Bad("rt-priority-float", "rates.loop_realtime_priority", "int",
        edit("rates", "loop_realtime_priority = 10.0")),
    Bad("rt-priority-bool", "rates.loop_realtime_priority", "int",
        edit("rates", "loop_realtime_priority = true")),
    Bad("clock-sync-choice", "links.clock_sync", "'mavlink', 'none'", edit("links", 'clock_sync = "gps"')),
    Bad("clock-sync-case", "links.clock_sync", "'mavlink', 'none'", edit("links", 'clock_sync = "MAVLINK"')),
    Bad("clock-sync-bool", "links.clock_sync", "str", edit("links", "clock_sync = false")),
    Bad("links-unknown-key", "links.clock_offset_s", "unknown key", edit("links", "clock_offset_s = 5.0")),
]


def write_case(root: Path, case: Bad) -> Path:
    for rel, data in case.files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    path = root / "deploy.toml"
    path.write_text(case.text)
    return path


def test_table_is_large_and_ids_unique() -> None:
    assert len(BAD) >= 25
    assert len({c.id for c in BAD}) == len(BAD)


@pytest.mark.parametrize("case", BAD, ids=[c.id for c in BAD])
def test_invalid_file_names_key_and_exits_2(case: Bad, tmp_path: Path) -> None:
    path = write_case(tmp_path, case)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert err.value.key == case.key
    assert msg.startswith(f"{path}: {case.key} = "), msg
    assert case.rule in msg, msg

    result = runner.invoke(app, ["config", "check", str(path)])
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert lines == [f"error: {msg}"]

    shown = runner.invoke(app, ["config", "show", str(path)])
    assert shown.exit_code == 2
    assert shown.stdout == ""


def test_missing_config_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    result = runner.invoke(app, ["config", "check", str(path)])
    assert result.exit_code == 2
    assert "does not exist" in result.stderr and str(path) in result.stderr


@pytest.mark.timeout(60)
def test_check_exit_codes_as_a_process(tmp_path: Path) -> None:
    bad = write_case(tmp_path, next(c for c in BAD if c.id == "d2-not-below-d1"))
    cmd = [sys.executable, "-c", "from gcs.cli import main; main()", "config", "check"]
    out = subprocess.run([*cmd, str(bad)], capture_output=True, text=True, timeout=50, check=False)
    assert out.returncode == 2
    assert "safety.d2_m = 1.0" in out.stderr
    ok = subprocess.run([*cmd, str(CONFIGS / "sim.toml")], capture_output=True, text=True, timeout=50,
                        check=False)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.startswith("OK ")


# --------------------------------------------------------------------------- valid files


def test_sim_toml_is_the_paper_team() -> None:
    cfg = load_config(CONFIGS / "sim.toml")
    assert cfg.fleet == "default"
    assert cfg.sysids == [1, 2, 3]
    assert [v.parsed_endpoint().url() for v in cfg.vehicles] == [
        f"udpin:127.0.0.1:{p}" for p in (14540, 14541, 14542)]
    assert {v.cross_section_m2 for v in cfg.vehicles} == {2.77e-6}
    d, s = cfg.detection, cfg.safety
    assert (d.beta_cps, d.a, d.alpha) == (0.00583, 1.7e4, 1e-3)
    assert (s.d1_m, s.d2_m, s.h_m, s.v_max_m_s, s.link_loss_s) == (1.5, 0.5, 0.5, 3.0, 3.5)
    assert cfg.scenario.name == "paper" and len(cfg.scenario.obstacles) == 8
    assert cfg.zenoh.endpoints == ["tcp/127.0.0.1:7447"]
    assert cfg.signing_key is None and cfg.signing.key_file is None
    assert cfg.warnings == ()
    assert cfg.keys.detection == "radswarm/default/detection"
    assert 0 < cfg.earliest_deadline_s < d.deadline_s
    cfg.zenoh_session_config()  # builds without opening anything


def test_minimal_file_takes_documented_defaults(tmp_path: Path) -> None:
    cfg = parse_config(vehicles((7, '"tcp:127.0.0.1:5760"')), base_dir=tmp_path)
    assert cfg.fleet == "default" and cfg.on_decision == "land"
    assert cfg.vehicles[0].cross_section_m2 == 2.77e-6
    assert (cfg.safety.d1_m, cfg.safety.d2_m, cfg.safety.h_m) == (1.5, 0.5, 0.5)
    assert (cfg.rates.loop_hz, cfg.rates.setpoint_hz, cfg.rates.telemetry_hz) == (100.0, 100.0, 50.0)
    assert cfg.rates.loop_realtime_priority == 0
    assert (cfg.planner.kappa, cfg.planner.lam, cfg.planner.lam_sq) == (50.0, 1e16, 4e5)
    assert cfg.detection.sequential is True
    assert {"fleet", "safety.d1_m", "vehicles[0].cross_section_m2", "rates.loop_hz"} <= cfg.defaulted
    assert "vehicles[0].endpoint" not in cfg.defaulted


def test_field_example_loads_with_a_generated_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    site = tmp_path / "site"
    (site / "keys").mkdir(parents=True)
    (site / "field.toml").write_bytes((CONFIGS / "field-example.toml").read_bytes())
    secret = secrets.token_bytes(32)
    (site / "keys" / "fleet.key").write_text(secret.hex() + "\n")
    init_ca(site / "certs", fleet="field-team-a")
    issue(site / "certs", "gcs")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_config(Path("..") / "site" / "field.toml")
    assert cfg.signing_key is not None and cfg.signing_key.secret == secret
    assert Path(cfg.signing.key_file) == (site / "keys" / "fleet.key").resolve()
    assert len(cfg.vehicles) == 4 and cfg.on_decision == "hold"
    assert not any(w.startswith("signing") for w in cfg.warnings)
    assert cfg.zenoh.tls is not None and Path(cfg.zenoh.key) == (site / "certs" / "gcs.key").resolve()
    assert cfg.zenoh_certificate is not None and cfg.zenoh_certificate.common_name == "gcs"


def test_relative_scenario_resolves_against_the_config_dir(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    light = (resources.files("protocol") / "worlds" / "paper-light.toml").read_bytes()
    (tmp_path / "cfg" / "worlds").mkdir(parents=True)
    (tmp_path / "cfg" / "worlds" / "mine.toml").write_bytes(light)
    path = tmp_path / "cfg" / "deploy.toml"
    path.write_text(edit("world", 'scenario = "worlds/mine.toml"'))
    monkeypatch.chdir(tmp_path)
    cfg = load_config(path)
    assert Path(cfg.world.scenario) == (tmp_path / "cfg" / "worlds" / "mine.toml").resolve()
    assert len(cfg.scenario.obstacles) == 4


def test_thin_deadline_margin_warns_but_passes(tmp_path: Path) -> None:
    t_min = load_config(CONFIGS / "sim.toml").earliest_deadline_s
    deadline = t_min * (1 + DEADLINE_WARN_MARGIN / 2)
    path = tmp_path / "thin.toml"
    path.write_text(config_text(detection=sec("detection", f"deadline_s = {deadline!r}")))
    cfg = load_config(path)
    assert len(cfg.warnings) == 1 and cfg.warnings[0].startswith("detection.deadline_s: ")
    result = runner.invoke(app, ["config", "check", str(path)])
    assert result.exit_code == 0
    assert result.stdout.startswith(f"OK {path}: ") and "1 warning(s)" in result.stdout
    assert result.stderr.startswith("warning: detection.deadline_s")


def test_unsigned_link_off_loopback_warns(tmp_path: Path) -> None:
    cfg = parse_config(config_text(vehicles=vehicles((1, '"udpin:0.0.0.0:14550"'))), base_dir=tmp_path)
    assert any(w.startswith("signing.key_file: ") and "vehicles[0].endpoint" in w for w in cfg.warnings)


def test_slow_team_warns_about_the_scenario_target(tmp_path: Path) -> None:
    cfg = parse_config(edit("safety", "v_max_m_s = 1.5"), base_dir=tmp_path)
    assert [w.split(":")[0] for w in cfg.warnings] == ["safety.v_max_m_s"]
    assert "1.8 m/s" in cfg.warnings[0]


def _signed(tmp_path: Path) -> tuple[Path, bytes]:
    secret = secrets.token_bytes(32)
    (tmp_path / "keys").mkdir()
    (tmp_path / "keys" / "fleet.key").write_bytes(secret)
    path = tmp_path / "signed.toml"
    path.write_text(edit("signing", 'key_file = "keys/fleet.key"'))
    return path, secret


def test_show_redacts_the_key(tmp_path: Path) -> None:
    path, secret = _signed(tmp_path)
    cfg = load_config(path)
    assert secret.hex() not in repr(cfg) and secret.hex() not in str(cfg.file_sections())
    result = runner.invoke(app, ["config", "show", str(path)])
    assert result.exit_code == 0, result.output
    for form in (secret.hex(), secret.hex().upper()):
        assert form not in result.output
    assert cfg.signing_key is not None
    assert f"# fingerprint {cfg.signing_key.fingerprint}" in result.stdout
    assert str((tmp_path / "keys" / "fleet.key").resolve()) in result.stdout


def test_show_prints_toml_that_loads_back_to_the_same_values(tmp_path: Path) -> None:
    path, _ = _signed(tmp_path)
    cfg = load_config(path)
    result = runner.invoke(app, ["config", "show", str(path)])
    assert result.exit_code == 0
    assert "link_loss_s = 3.5" in result.stdout
    again = parse_config(result.stdout, base_dir=tmp_path / "unrelated")
    assert again.file_sections() == cfg.file_sections()
    assert again.signing_key == cfg.signing_key


def test_show_marks_defaults(tmp_path: Path) -> None:
    path = tmp_path / "min.toml"
    path.write_text(vehicles((1, '"udpin:127.0.0.1:14541"')))
    out = runner.invoke(app, ["config", "show", str(path)]).stdout
    assert 'endpoint = "udpin:127.0.0.1:14541"\n' in out
    assert "d1_m = 1.5  # default\n" in out
    assert "# key_file not set: links are unsigned" in out


def test_deployment_config_is_frozen() -> None:
    cfg = load_config(CONFIGS / "sim.toml")
    assert isinstance(cfg, DeploymentConfig)
    with pytest.raises(AttributeError):
        cfg.fleet = "other"  # type: ignore[misc]
    with pytest.raises(AttributeError):
        cfg.safety.d1_m = 0.1  # type: ignore[misc]


# --------------------------------------------------------------------------- feasibility estimate


def _random_formations(rng: np.random.Generator, n: int, d1: float, d2: float, h: float,
                       count: int) -> list[np.ndarray]:
    """Vehicle-target distances of random formations at height h that respect d1 and d2."""
    out: list[np.ndarray] = []
    while len(out) < count:
        horiz = rng.uniform(-2.5, 2.5, size=(n, 2))
        pos = np.column_stack([horiz, np.full(n, h)])
        r = np.linalg.norm(pos, axis=1)
        gaps = np.linalg.norm(pos[:, None] - pos[None], axis=-1)[np.triu_indices(n, 1)]
        if np.all(r >= d2) and np.all(gaps >= d1):
            out.append(r)
    return out


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_estimate_is_optimistic_and_not_loose(n: int) -> None:
    rng = np.random.default_rng(6 + n)
    beta, a, alpha, chi, d1, d2, h = 0.00583, 1.7e4, 1e-3, 2.77e-6, 1.5, 0.5, 0.5
    est = estimate_earliest_deadline(np.full(n, chi), beta_cps=beta, a=a, alpha=alpha,
                                     d1_m=d1, d2_m=d2, vertical_m=h)
    sampled = [earliest_feasible_deadline(mu_of_distance(r, chi, beta, a), beta, alpha)
               for r in _random_formations(rng, n, d1, d2, h, 400)]
    assert est <= min(sampled)
    assert min(sampled) < 2.0 * est


def test_estimate_single_vehicle_is_exact_at_the_closest_distance() -> None:
    beta, a, alpha, chi = 0.00583, 1.7e4, 1e-3, 2.77e-6
    est = estimate_earliest_deadline([chi], beta_cps=beta, a=a, alpha=alpha, d1_m=1.5, d2_m=0.5,
                                     vertical_m=0.8)
    assert est == pytest.approx(earliest_feasible_deadline(mu_of_distance([0.8], chi, beta, a), beta, alpha))


def test_estimate_large_team_uses_the_ring() -> None:
    # With many vehicles a ring at d1/2 beats one close vehicle and the rest at d1 - d2.
    beta, a, alpha, chi = 0.00583, 1.7e4, 1e-3, 2.77e-6
    n = 10
    est = estimate_earliest_deadline(np.full(n, chi), beta_cps=beta, a=a, alpha=alpha, d1_m=1.5,
                                     d2_m=0.5, vertical_m=0.5)
    ring = earliest_feasible_deadline(mu_of_distance(np.full(n, 0.75), chi, beta, a), beta, alpha)
    assert est == pytest.approx(ring)


def test_toml_error_quotes_the_offending_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    head = THREE + "[safety]\nd1_m = 1.5\n"
    path.write_text(head + "d2_m = = 0.5\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert err.value.value == "d2_m = = 0.5"
    assert f"line {len(head.splitlines()) + 1}," in str(err.value)


# --------------------------------------------------------------------------- never a crash

_LEAVES = [
    ("top", "fleet"), ("top", "on_decision"), ("detection", "beta_cps"), ("detection", "a"),
    ("detection", "alpha"), ("detection", "deadline_s"), ("detection", "sequential"), ("safety", "d1_m"),
    ("safety", "d2_m"), ("safety", "h_m"), ("safety", "min_altitude_m"), ("safety", "link_loss_s"),
    ("world", "scenario"), ("planner", "kappa"), ("planner", "lam"), ("zenoh", "mode"),
    ("zenoh", "endpoints"), ("signing", "key_file"), ("rates", "loop_hz"), ("rates", "setpoint_hz"),
    ("rates", "telemetry_hz"), ("rates", "loop_realtime_priority"),
]
_TOML_VALUES = st.one_of(
    st.integers(min_value=-(2**63), max_value=2**63 - 1).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda x: "nan" if x != x else ("inf" if x == float("inf") else ("-inf" if x == -float("inf")
                                                                           else repr(x)))),
    st.booleans().map(lambda b: str(b).lower()),
    st.text(alphabet=st.characters(codec="utf-8", exclude_categories=["Cs", "Cc"]), max_size=20).map(
        lambda t: '"' + t.replace("\\", "\\\\").replace('"', '\\"') + '"'),
    st.just("[]"), st.just('["tcp/127.0.0.1:7447", 3]'), st.just("{x = 1}"),
)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(leaf=st.sampled_from(_LEAVES), value=_TOML_VALUES)
def test_any_value_loads_or_gives_a_config_error(leaf: tuple[str, str], value: str) -> None:
    section, key = leaf
    line = f"{key} = {value}\n"
    text = config_text(top=line) if section == "top" else edit(section, line.rstrip("\n"))
    try:
        cfg = parse_config(text, base_dir=REPO / "configs")
    except ConfigError as exc:
        assert str(exc).startswith("<config>: ")
    else:
        assert isinstance(cfg, DeploymentConfig)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(data=st.binary(max_size=200))
def test_arbitrary_bytes_give_a_config_error(data: bytes) -> None:
    with pytest.raises(ConfigError):
        parse_config(data)


# --------------------------------------------------------------------------- zenoh security


def _zenoh(endpoints: str, extra: str = "") -> str:
    return config_text(zenoh=f'[zenoh]\nmode = "client"\nendpoints = {endpoints}\n{extra}')


def test_a_plain_endpoint_off_loopback_is_refused_unless_insecure(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"zenoh.endpoints\[0\] = 'tcp/10.0.0.1:7447': a plain endpoint"):
        parse_config(_zenoh('["tcp/10.0.0.1:7447"]'), where="f.toml", base_dir=tmp_path)
    cfg = parse_config(_zenoh('["tcp/10.0.0.1:7447"]', "insecure = true\n"), where="f.toml",
                       base_dir=tmp_path)
    assert any(w.startswith("zenoh.insecure:") for w in cfg.warnings)
    assert cfg.zenoh_certificate is None and cfg.zenoh.tls is None


def test_tls_needs_all_three_files_and_a_trusted_certificate(tmp_path: Path) -> None:
    files = 'ca = "c/ca.pem"\ncert = "c/gcs.pem"\nkey = "c/gcs.key"\n'
    with pytest.raises(ConfigError, match=r"zenoh.endpoints\[0\].*needs zenoh.ca"):
        parse_config(_zenoh('["tls/localhost:7447"]'), where="f.toml", base_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"zenoh.key = None: zenoh.ca, zenoh.cert and zenoh.key go"):
        parse_config(_zenoh('["tls/localhost:7447"]', 'ca = "c/ca.pem"\ncert = "c/gcs.pem"\n'),
                     where="f.toml", base_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"zenoh.ca .*missing"):
        parse_config(_zenoh('["tls/localhost:7447"]', files), where="f.toml", base_dir=tmp_path)
    init_ca(tmp_path / "c")
    issue(tmp_path / "c", "gcs", days=1, now=datetime.now(UTC) - timedelta(days=2))
    with pytest.raises(ConfigError, match=r"zenoh.cert .*not now"):
        parse_config(_zenoh('["tls/localhost:7447"]', files), where="f.toml", base_dir=tmp_path)
    issue(tmp_path / "c", "gcs", force=True)
    cfg = parse_config(_zenoh('["tls/localhost:7447"]', files), where="f.toml", base_dir=tmp_path)
    assert cfg.zenoh_certificate is not None and cfg.zenoh_certificate.common_name == "gcs"
    assert cfg.zenoh.tls is not None and Path(cfg.zenoh.tls.key) == tmp_path / "c" / "gcs.key"


def test_show_names_the_certificate_its_ca_and_expiry_and_loads_back(tmp_path: Path) -> None:
    init_ca(tmp_path / "c", fleet="alpha")
    issue(tmp_path / "c", "gcs")
    path = tmp_path / "f.toml"
    files = 'ca = "c/ca.pem"\ncert = "c/gcs.pem"\nkey = "c/gcs.key"\n'
    path.write_text(_zenoh('["tls/localhost:7447"]', files))
    shown = runner.invoke(app, ["config", "show", str(path)])
    assert shown.exit_code == 0, shown.output
    assert "# certificate 'gcs' issued by 'alpha fleet CA', valid until" in shown.output
    assert "PRIVATE KEY" not in shown.output
    again = tmp_path / "again.toml"
    again.write_text(shown.output)
    assert load_config(again).zenoh == load_config(path).zenoh
    checked = runner.invoke(app, ["config", "check", str(path)])
    assert "zenoh mutual TLS (certificate 'gcs' of 'alpha fleet CA', expires" in checked.output


@pytest.mark.parametrize("endpoint", ["udpin:127.0.0.1:14550", "udpout:10.0.0.5:14550"])
def test_vehicles_behind_one_router_share_an_endpoint_and_check_and_show_say_so(tmp_path: Path,
                                                                               endpoint: str) -> None:
    path = tmp_path / "shared.toml"
    path.write_text(config_text(vehicles=vehicles((1, f'"{endpoint}"'), (2, '"udpin:127.0.0.1:14541"'),
                                                  (3, f'"{endpoint}"'), (4, f'"{endpoint}"'))))
    cfg = load_config(path)
    assert cfg.shared_endpoints == {endpoint: (1, 3, 4)}
    check = runner.invoke(app, ["config", "check", str(path)])
    assert check.exit_code == 0, check.output
    assert f"endpoint {endpoint} shared by sysids 1, 3, 4" in check.stdout
    show = runner.invoke(app, ["config", "show", str(path)])
    assert show.exit_code == 0, show.output
    assert f"# endpoint {endpoint} shared by sysids 1, 3, 4" in show.stdout
    assert f'endpoint = "{endpoint}"  # shared with sysid(s) 3, 4\n' in show.stdout
    assert 'endpoint = "udpin:127.0.0.1:14541"\n' in show.stdout
    assert parse_config(show.stdout, base_dir=tmp_path).file_sections() == cfg.file_sections()

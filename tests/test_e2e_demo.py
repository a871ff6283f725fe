"""End to end over real processes, UDP and Zenoh: ``gcs demo`` hot and cold.

Each test runs the real ``gcs demo`` (which opens the Zenoh router and starts
``sitl-sim`` and ``gcs serve`` as processes) and judges the run from what it
wrote (``summary.json``) and from a plain Zenoh client that imports nothing of
radswarm.
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import free_port
from ports import free_base

from gcs.config import load_config

ROOT = Path(__file__).resolve().parent.parent
GCS = str(Path(sys.executable).with_name("gcs"))

PLAIN_CLIENT = textwrap.dedent(
    """
    # A dashboard's view: only zenoh and json, no radswarm import.
    import json, sys, time, zenoh
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/timeout_ms", "-1")  # wait for the router: the demo opens it
    cfg.insert_json5("connect/exit_on_failure", "false")
    seen = {}
    bad = []
    def on_sample(sample):
        key = str(sample.key_expr)
        try:
            payload = json.loads(sample.payload.to_bytes())
            assert isinstance(payload, dict) and payload["v"] == 1
        except Exception as exc:
            bad.append(f"{key}: {exc}")
            return
        seen[key] = payload
    def on_alive(sample):
        seen.setdefault(str(sample.key_expr), {"alive": str(sample.kind)})
    print("ready", flush=True)
    with zenoh.open(cfg) as s:
        s.declare_subscriber("radswarm/default/**", on_sample)
        # history: tokens declared before this subscriber (gcs serve may be up first) count too
        s.liveliness().declare_subscriber("radswarm/default/alive/**", on_alive, history=True)
        deadline = time.monotonic() + float(sys.argv[1])
        while time.monotonic() < deadline:
            det = seen.get("radswarm/default/detection")
            if det and det.get("decision") != "pending" and len(seen) >= 9:
                break
            time.sleep(0.2)
    print(json.dumps({"keys": sorted(seen), "bad": bad,
                      "detection": seen.get("radswarm/default/detection")}), flush=True)
    """
)


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def _config_on_free_ports(tmp_path: Path) -> tuple[Path, int]:
    """configs/sim.toml with its Zenoh router and vehicle links moved to free ports."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    base = free_base(3)
    for k in range(3):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{base + k}")
    zport = free_port(socket.SOCK_STREAM)
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{zport}")
    path = tmp_path / "sim.toml"
    path.write_text(text)
    return path, zport


def _hot_config(tmp_path: Path) -> Path:
    """configs/sim.toml with a four times stronger source (a = 6.8e4, ~20 uCi).

    With the paper's 5 uCi the top detector sees ~0.12 counts/s: over a 50 s window the
    decision needs about four counts, and a hot target is missed roughly one run in three
    (the Chernoff PMD bound is 0.52). A test must not depend on that coin; the stronger
    source makes the hot decision near certain, and everything else stays the paper's.
    """
    text = (ROOT / "configs" / "sim.toml").read_text()
    assert "a = 1.7e4" in text
    path = tmp_path / "hot.toml"
    path.write_text(text.replace("a = 1.7e4", "a = 6.8e4"))
    return path


def _plan_pmd(config: Path) -> float:
    out = subprocess.run([GCS, "plan", "--config", str(config), "--json"], capture_output=True, text=True,
                         timeout=120, check=True)
    return float(json.loads(out.stdout)["qp"]["pmd_bound"])


def _check_safety(summary: dict, d1: float, d2: float) -> None:
    assert summary["min_vehicle_target_m"] >= d2, summary
    assert summary["min_inter_vehicle_m"] >= d1, summary


@pytest.mark.timeout(300)
def test_hot_demo_decides_radioactive_and_a_plain_client_decodes_every_key(tmp_path: Path) -> None:
    if not _port_free(7447):
        pytest.fail("tcp/127.0.0.1:7447 is taken: the demo's default router endpoint must be free")
    out_dir = tmp_path / "run"
    config = _hot_config(tmp_path)
    client = subprocess.Popen([sys.executable, "-c", PLAIN_CLIENT, "200"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        assert client.stdout is not None and client.stdout.readline().strip() == "ready"
        demo = subprocess.run([GCS, "demo", "--config", str(config), "--out", str(out_dir)],
                              capture_output=True, text=True, timeout=240)
        seen_text, client_err = client.communicate(timeout=60)
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert re.search(r"decided: target is RADIOACTIVE at t = [\d.]+ s", demo.stdout), demo.stdout

    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["v"] == 1 and summary["radioactive"] is True
    assert summary["pfa_bound"] <= 1e-3
    cfg = load_config(config)
    _check_safety(summary, cfg.safety.d1_m, cfg.safety.d2_m)
    # The flown formation is the plan's optimum, up to the obstacle rows active where the
    # target was at the decision (a networked run decides at a slightly different place each time).
    ratio = summary["formation_pmd_bound"] / _plan_pmd(config)
    assert 0.99 <= ratio <= 1.1, ratio
    for name in ("vehicle-1.tlog", "vehicle-2.tlog", "vehicle-3.tlog", "zenoh.jsonl", "report.html",
                 "top_view.png", "inter_vehicle.png", "vehicle_target.png", "navigation.png",
                 "detection.png"):
        assert (out_dir / name).stat().st_size > 0, name

    # gcs report re-renders the run from its tlogs and recorded samples alone.
    (out_dir / "top_view.png").unlink()
    again = subprocess.run([GCS, "report", str(out_dir)], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert (out_dir / "top_view.png").stat().st_size > 0
    rerendered = json.loads((out_dir / "summary.json").read_text())
    assert rerendered["radioactive"] is True
    assert rerendered["min_inter_vehicle_m"] == pytest.approx(summary["min_inter_vehicle_m"])
    bad = subprocess.run([GCS, "report", str(tmp_path / "no-such-run")], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "no-such-run" in bad.stderr

    seen = json.loads(seen_text.strip().splitlines()[-1])
    assert seen["bad"] == [], seen["bad"]
    expected = {"radswarm/default/target/track", "radswarm/default/formation",
                "radswarm/default/detection", "radswarm/default/alive/gcs"}
    for sysid in (1, 2, 3):
        expected |= {f"radswarm/default/vehicle/{sysid}/counts", f"radswarm/default/vehicle/{sysid}/state"}
    assert expected <= set(seen["keys"]), (expected - set(seen["keys"]), client_err)
    assert seen["detection"]["decision"] == "radioactive"


@pytest.mark.timeout(300)
def test_cold_demo_decides_not_radioactive(tmp_path: Path) -> None:
    config, _ = _config_on_free_ports(tmp_path)
    # A cold run decides at the deadline: a shorter window keeps the suite short, and the
    # decision rule is the same at any T.
    text = config.read_text()
    assert "deadline_s = 50.0" in text
    config.write_text(text.replace("deadline_s = 50.0", "deadline_s = 20.0"))
    out_dir = tmp_path / "run"
    demo = subprocess.run([GCS, "demo", "--cold", "--config", str(config), "--out", str(out_dir)],
                          capture_output=True, text=True, timeout=240)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert "decided: target is NOT radioactive" in demo.stdout, demo.stdout
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["radioactive"] is False
    cfg = load_config(config)
    _check_safety(summary, cfg.safety.d1_m, cfg.safety.d2_m)

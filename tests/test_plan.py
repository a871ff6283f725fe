"""``gcs plan``: JSON output against the library call, the table, and bad arguments (exit 2)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from gcs.cli import app
from gcs.cli.plan import resolve_inputs
from gcs.core.detection import DetectionModel, static_bound
from gcs.core.plan import PlanInputs, make_plan, plan_to_json

GCS = Path(sys.executable).parent / "gcs"


@pytest.mark.timeout(120)
def test_json_parses_and_matches_the_library_call() -> None:
    out = subprocess.run([str(GCS), "plan", "--json", "--vehicles", "3", "--deadline", "100",
                          "--altitude-floor", "0.5"], capture_output=True, text=True, timeout=110)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert set(got) == {"v", "vehicles", "deadline_s", "altitude_floor_m", "qp", "reference",
                        "earliest_feasible_deadline_s", "deadline_for_pmd_s"}
    assert (got["v"], got["vehicles"], got["deadline_s"], got["altitude_floor_m"]) == (1, 3, 100.0, 0.5)
    want = plan_to_json(make_plan(PlanInputs(vehicles=3, deadline_s=100.0, altitude_floor_m=0.5)))
    for part in ("qp", "reference"):
        assert set(got[part]) == {"positions_m", "distances_m", "mu", "p", "pmd_bound", "solve_ms"}
        for key in ("positions_m", "distances_m", "mu"):
            np.testing.assert_allclose(got[part][key], want[part][key], rtol=1e-9, atol=1e-9)
        assert got[part]["p"] == pytest.approx(want[part]["p"], rel=1e-9)
        assert got[part]["pmd_bound"] == pytest.approx(want[part]["pmd_bound"], rel=1e-9)
        assert got[part]["solve_ms"] > 0
        positions = np.asarray(got[part]["positions_m"])
        assert positions.shape == (3, 3) and np.all(positions[:, 2] >= 0.5 - 1e-6)
        # The figures are those of the positions printed (relative to the target, ENU).
        d = np.linalg.norm(positions, axis=1)
        np.testing.assert_allclose(got[part]["distances_m"], d, rtol=1e-12)
        m = DetectionModel()
        assert got[part]["pmd_bound"] == pytest.approx(
            static_bound(m.mu(d), m.beta_cps, 100.0, m.alpha).pmd_bound, rel=1e-9)
    assert got["qp"]["pmd_bound"] / got["reference"]["pmd_bound"] <= 1.01
    earliest = got["earliest_feasible_deadline_s"]
    assert earliest == pytest.approx(want["earliest_feasible_deadline_s"], rel=1e-9)
    assert 0 < got["earliest_feasible_deadline_s"] < got["deadline_for_pmd_s"]["0.05"] \
        < got["deadline_for_pmd_s"]["0.01"]


def test_table_shows_both_solutions() -> None:
    res = CliRunner().invoke(app, ["plan", "--vehicles", "2", "--deadline", "80"])
    assert res.exit_code == 0, res.output
    for text in ("QP eq. 4", "reference eq. 3", "PMD bound", "earliest feasible deadline", "T = 80 s"):
        assert text in res.output


@pytest.mark.parametrize("args,match", [
    (["--vehicles", "0"], "--vehicles"),
    (["--vehicles", "1000"], "--vehicles"),
    (["--deadline", "-5"], "--deadline"),
    (["--deadline", "inf"], "--deadline"),
    (["--altitude-floor", "-1"], "--altitude-floor"),
    (["--altitude-floor", "nan"], "--altitude-floor"),
    (["--deadline", "soon"], "--deadline"),
    (["--config", "no-such-file.toml"], "does not exist"),
])
def test_bad_arguments_exit_2_with_a_message(args: list[str], match: str) -> None:
    res = CliRunner().invoke(app, ["plan", *args])
    assert res.exit_code == 2
    assert match in res.output


def test_config_file_supplies_defaults_and_options_override(tmp_path: Path) -> None:
    cfg = tmp_path / "deploy.toml"
    cfg.write_text(
        "[[vehicles]]\nsysid = 1\nendpoint = 'udpin:127.0.0.1:14540'\ncross_section_m2 = 3e-6\n"
        "[[vehicles]]\nsysid = 2\nendpoint = 'udpin:127.0.0.1:14541'\ncross_section_m2 = 2.5e-6\n"
        "[detection]\ndeadline_s = 80.0\nalpha = 0.01\n"
        "[safety]\nh_m = 0.6\nmin_altitude_m = 0.3\nd1_m = 1.4\ntracking_margin_m = 0.1\n"
    )
    inputs = resolve_inputs(cfg, None, None, None)
    # The plan is the formation the station flies: d1 and d2 plus the tracking margin.
    assert (inputs.vehicles, inputs.deadline_s, inputs.altitude_floor_m) == (2, 80.0, 0.6)
    assert (inputs.d1_m, inputs.d2_m) == pytest.approx((1.5, 0.6))
    assert inputs.model.chi_m2 == 2.5e-6 and inputs.model.alpha == 0.01
    over = resolve_inputs(cfg, 4, 120.0, 0.8)
    assert (over.vehicles, over.deadline_s, over.altitude_floor_m) == (4, 120.0, 0.8)
    bad = tmp_path / "bad.toml"
    bad.write_text("[detection]\nalpha = 2.0\n")
    res = CliRunner().invoke(app, ["plan", "--config", str(bad)])
    assert res.exit_code == 2 and "error:" in res.output

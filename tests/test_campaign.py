"""gcs campaign: lockstep runs over seeds on a local process pool and on Dask, alike.

A tiny configuration keeps each run short: the paper's scenario with a source 100 times
stronger and a 1.5 s window, so a run is the take-off climb and the window (~3.5 s simulated).
The rows of the same seeds must be the same (but for wall time and the worker) on every
executor: a local ``ProcessPoolExecutor``, a Dask ``LocalCluster`` and a ``dask scheduler``
with two ``dask worker`` processes started here on loopback.
"""

from __future__ import annotations

import json
import logging
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import free_port, stop_process
from typer.testing import CliRunner

from gcs.campaign import (
    CampaignError,
    CampaignSpec,
    DrawParams,
    draw,
    is_hot,
    make_draws,
    read_rows,
    run_campaign,
)
from gcs.campaign.executors import campaign_executor
from gcs.campaign.report import PLOT_FILES, REPORT_FILE, render_campaign
from gcs.campaign.stats import clopper_pearson
from gcs.cli import app
from gcs.config import DeploymentConfig, load_config, parse_config
from gcs.lockstep import base_spawns, run_lockstep

ROOT = Path(__file__).resolve().parent.parent
Tiny = tuple[DeploymentConfig, Path]  # the tiny configuration and its file
Local = tuple[Path, list[dict[str, Any]]]  # the local campaign's directory and rows
SEEDS = 4
MAX_TIME_S = 8.0


def _tiny_text() -> str:
    text = (ROOT / "configs" / "sim.toml").read_text()
    # The window opens at the team's first tick: 8 s of simulated time hold a 1.5 s window.
    for old, new in (("a = 1.7e4 ", "a = 1.7e6 "), ("deadline_s = 50.0", "deadline_s = 1.5"),
                     ('window_opens = "formation"', 'window_opens = "team"')):
        assert old in text
        text = text.replace(old, new)
    return text


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Tiny:
    path = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    path.write_text(_tiny_text().replace('scenario = "paper"', 'scenario = "paper"  # built-in'))
    return load_config(path), path


@pytest.fixture(scope="module")
def pool() -> Iterator[Any]:
    with campaign_executor(None, 2) as (ex, info):
        assert info.workers == 2
        yield ex


@pytest.fixture(scope="module")
def local(tiny: Tiny, pool: Any, tmp_path_factory: pytest.TempPathFactory
          ) -> Local:
    out = tmp_path_factory.mktemp("local")
    res = run_campaign(CampaignSpec(tiny[0], SEEDS, max_time_s=MAX_TIME_S), out, pool)
    assert res.failed == {} and not res.interrupted
    return out, res.rows


def _same(row: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in row.items() if k not in ("wall_time_s", "worker")}


def test_a_campaign_of_four_seeds_on_local_processes(local: Local,
                                                     tiny: Tiny) -> None:
    out, rows = local
    cfg = tiny[0]
    assert [r["seed"] for r in rows] == list(range(SEEDS))
    assert [r["hot"] for r in rows] == [is_hot(s, 0.5) for s in range(SEEDS)] == [False, True, False, True]
    on_disk = sorted(read_rows(out / "runs.jsonl"), key=lambda r: r["seed"])
    assert on_disk == rows
    for r in rows:
        assert r["decision"] in ("radioactive", "not_radioactive", "inconclusive")
        assert r["draw"]["seed"] == r["seed"] and r["draw"]["hot"] == r["hot"]
        assert r["flown_window_s"] == pytest.approx(cfg.detection.deadline_s)
        assert 0.0 < r["flown_pmd_bound"] <= 1.0 and 0.0 < r["formation_pmd_bound"] <= 1.0
        assert r["pfa_bound"] == pytest.approx(cfg.detection.alpha)
        assert r["min_inter_vehicle_m"] > cfg.safety.d1_m and r["min_vehicle_target_m"] > cfg.safety.d2_m
        assert r["contacts"] == 0
        # the run flew on to the deadline after an early decision
        assert r["sim_time_s"] >= r["window_start_s"] + cfg.detection.deadline_s
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["identity"]["hot_fraction"] == 0.5 and len(meta["identity"]["config_hash"]) == 64
    assert meta["config"]["rule"] == cfg.detection.decision_rule == "sequential"
    assert meta["config"]["exact_rho"] is None
    paths = render_campaign(out)
    for name in (*PLOT_FILES, REPORT_FILE):
        assert paths[name].stat().st_size > 1000, name
        if name.endswith(".png"):
            assert paths[name].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Clopper-Pearson" in (out / REPORT_FILE).read_text()


def test_a_dask_local_cluster_gives_the_same_rows(
        local: Local, tiny: Tiny, tmp_path: Path) -> None:
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster, set_as_default=False) as client:
        ex = client.get_executor(pure=False)
        res = run_campaign(CampaignSpec(tiny[0], SEEDS, max_time_s=MAX_TIME_S), tmp_path, ex)
    assert res.failed == {}
    assert [_same(r) for r in res.rows] == [_same(r) for r in local[1]]


@pytest.fixture()
def dask_cluster(tmp_path: Path) -> Iterator[tuple[str, list[subprocess.Popen[bytes]]]]:
    """A ``dask scheduler`` and two ``dask worker`` processes (no nanny: the worker is the process)."""
    dask = str(Path(sys.executable).parent / "dask")
    port = free_port(socket.SOCK_STREAM)
    address = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    logs = []
    try:
        cmds = [[dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"]]
        cmds += [[dask, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                  "--host", "127.0.0.1", "--name", f"campaign-{k}", "--death-timeout", "60"] for k in (1, 2)]
        for k, cmd in enumerate(cmds):
            log = (tmp_path / f"dask-{k}.log").open("wb")
            logs.append(log)
            procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT))
        yield address, procs[1:]
    finally:
        for p in procs:  # all at once: each shuts down on its own
            p.terminate()
        for p in procs:
            stop_process(p)
        for log in logs:
            log.close()


def test_a_dask_scheduler_and_two_workers_run_the_cli_campaign_alike(
        local: Local, tiny: Tiny, tmp_path: Path,
        dask_cluster: tuple[str, list[subprocess.Popen[bytes]]]) -> None:
    address, workers = dask_cluster
    out = tmp_path / "campaign"
    # --workers 2: wait (up to --connect-timeout) for both workers to register before submitting
    result = CliRunner().invoke(app, [
        "campaign", "--config", str(tiny[1]), "--runs", str(SEEDS), "--out", str(out),
        "--max-time", str(MAX_TIME_S), "--scheduler", address, "--workers", "2", "--connect-timeout", "60"])
    assert result.exit_code == 0, result.output
    assert "(2 workers)" in result.stdout and f"[{SEEDS}/{SEEDS}]" in result.stdout
    rows = sorted(read_rows(out / "runs.jsonl"), key=lambda r: r["seed"])
    assert [_same(r) for r in rows] == [_same(r) for r in local[1]]
    ran_on = {int(r["worker"].rsplit(":", 1)[1]) for r in rows}
    assert ran_on == {p.pid for p in workers}
    assert (out / REPORT_FILE).exists()


def test_a_resumed_campaign_runs_only_the_missing_seeds(
        local: Local, tiny: Tiny, pool: Any,
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    cfg = tiny[0]
    first = run_campaign(CampaignSpec(cfg, 2, max_time_s=MAX_TIME_S), tmp_path, pool)
    assert (first.new, first.skipped) == (2, 0)
    runs = tmp_path / "runs.jsonl"
    whole = runs.read_bytes()
    # a campaign killed while writing its third row
    runs.write_bytes(whole + json.dumps(local[1][3]).encode()[:57])
    with caplog.at_level(logging.WARNING, logger="gcs.campaign.store"):
        again = run_campaign(CampaignSpec(cfg, SEEDS, max_time_s=MAX_TIME_S), tmp_path, pool)
    assert "truncated last line" in caplog.text
    assert (again.new, again.skipped) == (2, 2)
    assert [_same(r) for r in again.rows] == [_same(r) for r in local[1]]
    lines = runs.read_text().splitlines()
    assert len(lines) == SEEDS and all(json.loads(x)["seed"] in range(SEEDS) for x in lines)
    assert runs.read_bytes().startswith(whole)
    # nothing left to do: no run at all
    done = run_campaign(CampaignSpec(cfg, SEEDS, max_time_s=MAX_TIME_S), tmp_path, pool)
    assert (done.new, done.skipped) == (0, SEEDS)
    # another configuration, or another hot fraction, is refused before anything runs
    other = parse_config(_tiny_text().replace("deadline_s = 1.5", "deadline_s = 1.6"), where="other",
                         base_dir=ROOT / "configs")
    with pytest.raises(CampaignError, match="another configuration"):
        run_campaign(CampaignSpec(other, SEEDS, max_time_s=MAX_TIME_S), tmp_path, pool)
    with pytest.raises(CampaignError, match="hot_fraction"):
        run_campaign(CampaignSpec(cfg, SEEDS, hot_fraction=0.25, max_time_s=MAX_TIME_S), tmp_path, pool)
    assert len(runs.read_text().splitlines()) == SEEDS


def test_draws_differ_between_seeds_repeat_for_a_seed_and_keep_spawns_apart() -> None:
    cfg = load_config(ROOT / "configs" / "sim.toml")
    spec = CampaignSpec(cfg, 200, hot_fraction=0.3)
    draws = make_draws(spec, spec.seeds)
    assert draws == make_draws(spec, spec.seeds)
    assert draws[7] == make_draws(spec, [7])[0]
    base = base_spawns(cfg)
    d1 = cfg.safety.d1_m
    for d in draws:
        p = np.asarray(d.spawns_enu)
        off = np.asarray(d.spawn_offsets_enu)
        np.testing.assert_allclose(p, base + off, atol=1e-12)
        assert np.all(np.linalg.norm(off[:, :2], axis=1) <= spec.draw_params.spawn_jitter_m + 1e-12)
        assert np.all(off[:, 2] == 0.0)
        sep = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(len(p), 1)]
        assert sep.min() > cfg.safety.formation_d1_m > d1
        assert cfg.scenario.obstacle_distance(p + np.array([0.0, 0.0, 0.5])).min() > 0.65
        assert 0.0 <= d.target_t0_s <= spec.draw_params.target_t0_max_s
        assert np.hypot(*d.target_shift_enu) <= spec.draw_params.target_shift_m
        assert d.track_noise_m == spec.draw_params.track_noise_m
    for key in ("spawn_offsets_enu", "target_t0_s", "target_shift_enu", "track_noise_seed"):
        assert len({repr(getattr(d, key)) for d in draws}) == len(draws), key
    assert sum(d.hot for d in draws) == 60  # 0.3 of 200 consecutive seeds, exactly
    assert [is_hot(s, 0.0) for s in range(50)] == [False] * 50
    assert [is_hot(s, 1.0) for s in range(50)] == [True] * 50
    # a tighter rule is kept by redrawing (d1 = 1.9 m against spawns 2 m apart)
    tight = draw(3, hot_fraction=0.5, base_spawns_enu=base, scenario=cfg.scenario, min_separation_m=1.9,
                 params=DrawParams(spawn_jitter_m=0.5))
    q = np.asarray(tight.spawns_enu)
    assert np.linalg.norm(q[:, None] - q[None], axis=-1)[np.triu_indices(3, 1)].min() > 1.9
    # the run starts where the draw says: spawns moved, the target further along its (moved) path
    d = draws[5]
    res = run_lockstep(cfg, hot=d.hot, seed=d.seed, max_ticks=1, spawn_offsets_enu=d.spawn_offsets_enu,
                       target_t0_s=d.target_t0_s, target_shift_enu=d.target_shift_enu,
                       track_noise_m=d.track_noise_m, track_noise_seed=d.track_noise_seed)
    np.testing.assert_allclose(res.spawns_enu, d.spawns_enu, atol=1e-12)
    unmoved = run_lockstep(cfg, seed=d.seed, max_ticks=1)
    assert np.linalg.norm(res.target_enu[0] - unmoved.target_enu[0]) > 0.1


def test_clopper_pearson_intervals() -> None:
    assert clopper_pearson(0, 0) == (0.0, 1.0)
    lo, hi = clopper_pearson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** 0.1)
    lo, hi = clopper_pearson(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** 0.1)


@pytest.mark.parametrize(("args", "message"), [
    (["--runs", "0"], "--runs must be at least 1, got 0"),
    (["--runs", "4", "--hot-fraction", "1.5"], "--hot-fraction must be in [0, 1], got 1.5"),
    (["--runs", "4", "--hot-fraction", "-0.1"], "--hot-fraction must be in [0, 1], got -0.1"),
    (["--runs", "4", "--workers", "0"], "--workers must be at least 1, got 0"),
    (["--runs", "4", "--scheduler", "tcp://127.0.0.1:{port}", "--connect-timeout", "1"],
     "cannot reach the Dask scheduler at tcp://127.0.0.1:{port} within 1 s"),
    (["--runs", "4", "--scheduler", "localhost"], "is not a Dask scheduler address"),
])
def test_bad_arguments_get_one_line_and_exit_code_2(tmp_path: Path, args: list[str], message: str) -> None:
    port = str(free_port(socket.SOCK_STREAM))  # nothing listens there
    args = [a.replace("{port}", port) for a in args]
    result = CliRunner().invoke(app, ["campaign", "--config", str(ROOT / "configs" / "sim.toml"),
                                      "--out", str(tmp_path / "c"), *args])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gcs campaign: "), result.stderr
    assert message.replace("{port}", port) in lines[0]
    assert not (tmp_path / "c" / "runs.jsonl").exists()


def test_campaign_report_of_a_directory_that_is_not_a_campaign(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["campaign-report", str(tmp_path)])
    assert result.exit_code == 2
    assert result.stderr.strip() == (f"gcs campaign-report: {tmp_path}: no campaign.json; "
                                     "not a campaign directory")


def test_the_cli_refuses_another_configuration_before_starting_workers(tiny: Tiny, tmp_path: Path) -> None:
    from gcs.campaign.store import open_campaign

    spec = CampaignSpec(tiny[0], SEEDS, max_time_s=MAX_TIME_S)
    open_campaign(tmp_path, spec.identity(), source=str(tiny[1]), runs=SEEDS, first_seed=0)
    result = CliRunner().invoke(app, ["campaign", "--config", str(ROOT / "configs" / "sim.toml"),
                                      "--runs", "4", "--out", str(tmp_path), "--max-time", str(MAX_TIME_S)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "holds a campaign started with another configuration" in lines[0]
    assert result.stdout == ""  # no executor was made

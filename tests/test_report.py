"""gcs/report/ on a synthetic run: real tlogs packed with pymavlink, a recorder-format zenoh.jsonl.

The geometry (ENU m, t in s since T0, telemetry 20 Hz, target 10 Hz, 10 s):

- MAV 1 hovers at (0, 0, 1), armed, EXTENDED_SYS_STATE in air;
- MAV 2 flies (3, 0.4 t, 1), armed, sends no EXTENDED_SYS_STATE (airborne by the armed-and-high rule);
- MAV 3 stands disarmed on the ground at (1, 0, 0);
- the target drives (-5 + t, -2, 0).

By hand: the only airborne pair is 1-2 with |x1 - x2| = sqrt(9 + 0.16 t^2), smallest 3 at t = 0;
at any time pair 1-3 is closest, sqrt(2); the target comes closest to MAV 3 at t = 6 (2.0 m)
and, of the airborne ones, to MAV 1 at t = 5 (sqrt(5) m).
"""

from __future__ import annotations

import base64
import json
import math
import struct
from html.parser import HTMLParser
from pathlib import Path

import matplotlib.image
import msgspec
import numpy as np
import pytest

from gcs.report import (
    PLOT_FILES,
    SCENARIO_FILE,
    SUMMARY_FILE,
    RunDataError,
    airborne_mask,
    hold_on_grid,
    interpolate_on_grid,
    load_run,
    render,
    summarize,
    summary_line,
)
from gcs.rundir import ZENOH_LOG
from protocol.frames import enu_to_ned
from protocol.mavlink import mavlink, px4_custom_mode
from protocol.topics import CountBatch, Detection, Formation, TargetTrack, VehicleState, encode
from protocol.world import Cylinder, Scenario, load_scenario

T0 = 1_765_700_000.0
FLEET = "synth"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def vehicle_pos(sysid: int, t: float) -> tuple[float, float, float]:
    return {1: (0.0, 0.0, 1.0), 2: (3.0, 0.4 * t, 1.0), 3: (1.0, 0.0, 0.0)}[sysid]


def target_pos(t: float) -> tuple[float, float, float]:
    return (-5.0 + t, -2.0, 0.0)


def tlog_record(mav, msg, t: float) -> bytes:
    return struct.pack(">Q", round(t * 1e6)) + msg.pack(mav)


def write_tlog(path: Path, sysid: int, silent: tuple[float, float] | None = None) -> None:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    foreign = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
    armed = sysid in (1, 2)
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    out = bytearray()
    for k in range(201):
        t = k * 0.05
        if silent is not None and silent[0] < t < silent[1]:
            continue
        if k % 20 == 0:
            out += tlog_record(mav, mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, px4_custom_mode(6),
                mavlink.MAV_STATE_ACTIVE), T0 + t)
        if k % 4 == 0 and sysid != 2:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR if sysid == 1 else mavlink.MAV_LANDED_STATE_ON_GROUND
            out += tlog_record(mav, mav.extended_sys_state_encode(0, landed), T0 + t)
        x, y, z = enu_to_ned(vehicle_pos(sysid, t))
        out += tlog_record(mav, mav.local_position_ned_encode(int(t * 1000), x, y, z, 0, 0, 0), T0 + t)
        if sysid == 1 and k == 100:
            # A message from another system in this tlog must not become MAV 1's position.
            stray = foreign.local_position_ned_encode(0, 50.0, 50.0, -5.0, 0, 0, 0)
            out += tlog_record(foreign, stray, T0 + t)
    path.write_bytes(bytes(out))


def zenoh_lines() -> list[dict]:
    pre = f"radswarm/{FLEET}"
    lines: list[dict] = [{"t": T0, "key": f"{pre}/alive/gcs", "alive": True}]
    for k in range(101):
        t = k * 0.1
        lines.append({"t": T0 + t, "key": f"{pre}/target/track",
                      "payload": json.loads(encode(TargetTrack(t=T0 + t, pos_enu=target_pos(t))))})
        if k % 10 == 0:
            s = k // 10
            decided = s >= 8
            # The first 3 s have too little information for a finite threshold.
            det = Detection(t=T0 + t, elapsed_s=t, deadline_s=10.0, statistic=0.5 * s,
                            threshold=4.0 if s >= 3 else None, feasible=s >= 3,
                            pmd_bound_projected=0.01 if s >= 1 else None,
                            pfa_bound=1e-3, pmd_bound=0.5 * math.exp(-0.3 * s),
                            decision="radioactive" if decided else "pending",
                            decided_at_s=8.0 if decided else None, gaps=1)
            lines.append({"t": T0 + t, "key": f"{pre}/detection", "payload": json.loads(encode(det))})
            form = Formation(t=T0 + t, sysids=[1, 2, 3], goals_enu=[(0.0, 0.0, 1.0)] * 3,
                             weights=[0.5, 0.3, 0.2], status="solved", pmd_bound=0.02 + 0.001 * s)
            lines.append({"t": T0 + t, "key": f"{pre}/formation", "payload": json.loads(encode(form))})
            for sysid in (1, 2, 3):
                # MAV 2's link drops once, at t = 4 s.
                st = VehicleState(t=T0 + t, sysid=sysid, pos_enu=vehicle_pos(sysid, t), phi=1.0 - 0.08 * t,
                                  link_up=not (sysid == 2 and s == 4))
                lines.append({"t": T0 + t, "key": f"{pre}/vehicle/{sysid}/state",
                              "payload": json.loads(encode(st))})
            if s != 5:  # batch 5 of MAV 1 is lost
                cb = CountBatch(sysid=1, seq=s, t0=T0 + t, t1=T0 + t + 1.0, counts=2)
                lines.append({"t": T0 + t, "key": f"{pre}/vehicle/1/counts",
                              "payload": json.loads(encode(cb))})
    lines.append({"t": T0 + 3.0, "key": f"{pre}/formation", "raw": "{oops", "error": "not JSON"})
    lines.append({"t": T0 + 9.5, "key": f"{pre}/alive/gcs", "alive": False})
    return lines


def make_run_dir(d: Path) -> Path:
    """The synthetic run (module docstring) in a new directory ``d``; test_report_mcap.py uses it too."""
    d.mkdir()
    for sysid in (1, 2, 3):
        write_tlog(d / f"vehicle-{sysid}.tlog", sysid)
    (d / ZENOH_LOG).write_text("".join(json.dumps(r) + "\n" for r in zenoh_lines()))
    return d


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    return make_run_dir(tmp_path / "run")


def test_load_run_reads_positions_in_enu_and_every_series(run_dir: Path) -> None:
    run = load_run(run_dir)
    assert run.fleet == FLEET
    assert run.sysids == [1, 2, 3]
    v2 = run.vehicles[2]
    assert v2.t_s.size == 201
    np.testing.assert_allclose(v2.pos_enu_m[-1], (3.0, 4.0, 1.0), atol=1e-6)
    np.testing.assert_allclose(run.vehicles[1].pos_enu_m, np.tile((0.0, 0.0, 1.0), (201, 1)), atol=1e-6)
    assert run.vehicles[1].armed.all() and not run.vehicles[3].armed.any()
    assert run.vehicles[2].landed_t_s.size == 0
    assert set(run.vehicles[3].landed_state) == {mavlink.MAV_LANDED_STATE_ON_GROUND}
    assert run.target.t_s.size == 101
    assert run.detection.decision[-1] == "radioactive"
    det = run.detection
    assert np.isnan(det.threshold[:3]).all() and (det.threshold[3:] == 4.0).all()
    assert not det.feasible[:3].any() and det.feasible[3:].all()
    assert np.isnan(det.pmd_bound_projected[0]) and (det.pmd_bound_projected[1:] == 0.01).all()
    assert run.states[2].phi[-1] == pytest.approx(0.2)
    assert run.counts[1].batches == 10 and run.counts[1].missing_batches == 1 and run.counts[1].counts == 20
    assert run.zenoh_malformed == 1
    assert run.liveliness == ((T0, "gcs", True), (T0 + 9.5, "gcs", False))
    assert any("other systems" in w for w in run.warnings)
    assert run.t0_s == pytest.approx(T0)


def test_summary_matches_the_hand_computed_geometry(run_dir: Path) -> None:
    s = summarize(load_run(run_dir), 1.5, 0.5, scenario="paper")
    assert s["v"] == 1 and s["fleet"] == FLEET and s["n_vehicles"] == 3
    assert s["radioactive"] is True and s["decision"] == "radioactive"
    assert s["decided_at_s"] == 8.0
    assert s["pmd_bound"] == pytest.approx(0.5 * math.exp(-3.0))
    assert s["pfa_bound"] == pytest.approx(1e-3)
    assert s["statistic"] == 5.0 and s["threshold"] == 4.0 and s["deadline_s"] == 10.0 and s["gaps"] == 1
    assert s["formation_pmd_bound"] == pytest.approx(0.03)
    assert s["min_inter_vehicle_m"] == pytest.approx(3.0, abs=1e-6)
    assert s["min_inter_vehicle_pair"] == [1, 2]
    assert s["min_inter_vehicle_at_s"] == pytest.approx(0.0, abs=1e-6)
    assert s["min_inter_vehicle_all_m"] == pytest.approx(math.sqrt(2.0), abs=1e-6)
    assert s["min_vehicle_target_m"] == pytest.approx(2.0, abs=1e-6)
    assert s["min_vehicle_target_sysid"] == 3
    assert s["min_vehicle_target_at_s"] == pytest.approx(6.0, abs=1e-6)
    assert s["min_vehicle_target_airborne_m"] == pytest.approx(math.sqrt(5.0), abs=1e-6)
    assert s["d1_ok"] is True and s["d2_ok"] is True
    assert s["d1_violated_s"] == 0.0 and s["d2_violated_s"] == 0.0
    assert s["duration_s"] == pytest.approx(10.0)
    v = s["vehicles"]
    assert v["1"]["airborne_s"] == pytest.approx(10.0, abs=0.05)
    assert v["2"]["airborne_s"] == pytest.approx(10.0, abs=0.05)
    assert v["3"]["airborne_s"] == 0.0
    assert v["2"]["max_altitude_m"] == pytest.approx(1.0)
    assert v["1"]["count_batches"] == 10 and v["1"]["missing_count_batches"] == 1
    assert v["1"]["max_heartbeat_gap_s"] == pytest.approx(1.0)
    assert v["1"]["max_position_gap_s"] == pytest.approx(0.05)
    assert (v["1"]["link_losses"], v["2"]["link_losses"]) == (0, 1)
    assert s["liveliness"] == {"gcs": {"appeared": 1, "disappeared": 1}}
    assert s["zenoh_malformed"] == 1


def test_violation_times_against_tighter_distances(run_dir: Path) -> None:
    # d1 = 3.2: 9 + 0.16 t^2 < 10.24 for t < sqrt(7.75) s.
    # d2 = 2.1: MAV 3 is within it while |t - 6| < sqrt(0.41) s.
    s = summarize(load_run(run_dir), 3.2, 2.1)
    assert s["d1_ok"] is False and s["d2_ok"] is False
    assert s["d1_violated_s"] == pytest.approx(math.sqrt(7.75), abs=0.05)
    assert s["d2_violated_s"] == pytest.approx(2 * math.sqrt(0.41), abs=0.05)
    with pytest.raises(ValueError, match="d2 < d1"):
        summarize(load_run(run_dir), 1.0, 1.5)
    with pytest.raises(ValueError, match="d1_m"):
        summarize(load_run(run_dir), float("nan"), 0.5)


class _Refs(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[tuple[str, str, str]] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append(tag)
        for name, value in attrs:
            if name in ("src", "href", "srcset", "data", "action", "poster"):
                self.refs.append((tag, name, value or ""))


def test_render_writes_valid_pngs_a_self_contained_page_and_a_deterministic_summary(run_dir: Path) -> None:
    paths = render(run_dir, "paper", 1.5, 0.5)
    assert [p.name for p in paths] == [SUMMARY_FILE, *PLOT_FILES, "telemetry.mcap", "report.html"]
    for name in PLOT_FILES:
        data = (run_dir / name).read_bytes()
        assert data.startswith(PNG_MAGIC), name
        height, width, _ = matplotlib.image.imread(run_dir / name).shape
        assert height > 300 and width > 500, name
    page = (run_dir / "report.html").read_text(encoding="utf-8")
    parser = _Refs()
    parser.feed(page)
    assert "http:" not in page and "https:" not in page and "url(" not in page
    assert {"script", "link", "iframe"}.isdisjoint(parser.tags)
    imgs = [v for tag, name, v in parser.refs if tag == "img"]
    assert len(imgs) == len(parser.refs) == len(PLOT_FILES)
    for name, src in zip(PLOT_FILES, imgs, strict=True):
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]) == (run_dir / name).read_bytes()
    assert "decided: RADIOACTIVE" in page
    first = (run_dir / SUMMARY_FILE).read_bytes()
    summary = json.loads(first)
    assert summary["scenario"] == "paper" and summary["min_inter_vehicle_pair"] == [1, 2]
    render(run_dir, "paper", 1.5, 0.5)
    assert (run_dir / SUMMARY_FILE).read_bytes() == first


def test_rerender_takes_world_defaults_and_extra_fields_from_the_run(run_dir: Path) -> None:
    # A world that exists nowhere but in the run directory once rendered.
    world = msgspec.structs.replace(load_scenario("paper-light"), name="field-site",
                                    obstacles=[Cylinder(center=(2.0, 2.0, 1.0), radius=0.7, height=2.0)])
    render(run_dir, world, 3.2, 2.1, extra={"loop_overruns": 7, "decision": "x"})
    assert msgspec.json.decode((run_dir / SCENARIO_FILE).read_bytes(), type=Scenario, strict=False) == world
    render(run_dir)
    assert msgspec.json.decode((run_dir / SCENARIO_FILE).read_bytes(), type=Scenario, strict=False) == world
    s = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert (s["scenario"], s["d1_m"], s["d2_m"]) == ("field-site", 3.2, 2.1)
    assert s["loop_overruns"] == 7
    assert s["decision"] == "radioactive"  # computed fields win over extras
    assert s["d1_ok"] is False
    (run_dir / SCENARIO_FILE).write_text('{"workspace": ')
    with pytest.raises(RunDataError, match=SCENARIO_FILE):
        render(run_dir)


def test_a_run_without_decision_or_target_still_renders(run_dir: Path) -> None:
    (run_dir / ZENOH_LOG).write_text(json.dumps({"t": T0, "key": f"radswarm/{FLEET}/alive/gcs",
                                                 "alive": True}) + "\n" + '{"t": 17')
    render(run_dir, "paper", 1.5, 0.5)
    s = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert s["radioactive"] is None and s["decision"] == "none"
    assert s["min_vehicle_target_m"] is None and s["d2_ok"] is None
    assert s["min_inter_vehicle_m"] == pytest.approx(3.0, abs=1e-6)
    assert any("truncated" in w for w in s["warnings"])
    assert any("no detection samples" in w for w in s["warnings"])
    assert "no decision" in (run_dir / "report.html").read_text()


def corrupt_tlog(d: Path) -> None:
    rng = np.random.default_rng(6)
    (d / "vehicle-2.tlog").write_bytes(rng.integers(0, 256, 4000, dtype=np.uint8).tobytes())


@pytest.mark.parametrize(
    ("damage", "names"),
    [
        (lambda d: [p.unlink() for p in d.glob("*.tlog")], "vehicle-<sysid>.tlog"),
        (lambda d: (d / ZENOH_LOG).unlink(), ZENOH_LOG),
        (corrupt_tlog, "vehicle-2.tlog"),
        (lambda d: (d / "vehicle-3.tlog").write_bytes(b""), None),
        (lambda d: (d / ZENOH_LOG).write_bytes(b"\x00garbage\n{not json\n"), ZENOH_LOG),
        (lambda d: [p.unlink() for p in d.iterdir()] and d.rmdir(), "does not exist"),
    ],
    ids=["no-tlogs", "no-zenoh", "corrupt-tlog", "empty-tlog-is-a-warning", "corrupt-zenoh", "no-dir"],
)
def test_incomplete_run_directory_gives_an_error_naming_the_file(run_dir: Path, damage, names) -> None:
    damage(run_dir)
    if names is None:
        s = summarize(load_run(run_dir), 1.5, 0.5)
        assert s["vehicles"]["3"]["positions"] == 0
        assert any("vehicle-3.tlog is empty" in w for w in s["warnings"])
        return
    with pytest.raises(RunDataError, match=names.replace("<", ".").replace(">", ".")):
        render(run_dir, "paper", 1.5, 0.5)
    assert not (run_dir / "report.html").exists()


def test_interpolation_leaves_gaps_and_edges_empty() -> None:
    t = np.array([0.0, 1.0, 5.0, 6.0])
    v = np.array([[0.0], [1.0], [5.0], [6.0]])
    grid = np.array([-0.5, 0.5, 2.0, 5.5, 6.5, 1.0, 5.0])
    out = interpolate_on_grid(t, v, grid, max_gap_s=1.5)[:, 0]
    assert np.isnan(out[[0, 2, 4]]).all()
    np.testing.assert_allclose(out[[1, 3, 5, 6]], [0.5, 5.5, 1.0, 5.0])
    held = hold_on_grid(np.array([1.0, 3.0]), np.array([True, False]), np.array([0.0, 1.0, 2.0, 3.5]), False)
    assert held.tolist() == [False, True, True, False]


def test_airborne_rule() -> None:
    ground, air, undefined = (mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR,
                              mavlink.MAV_LANDED_STATE_UNDEFINED)
    z = np.array([0.0, 0.0, 0.5, 0.5, 0.05, np.nan])
    armed = np.array([False, True, True, False, True, True])
    landed = np.array([air, ground, undefined, undefined, undefined, undefined])
    assert airborne_mask(z, armed, landed).tolist() == [True, False, True, False, False, False]


def test_a_run_whose_only_vehicle_was_never_heard_renders_with_warnings(run_dir: Path) -> None:
    for p in run_dir.glob("vehicle-*.tlog"):
        p.unlink()
    (run_dir / "vehicle-1.tlog").write_bytes(b"")
    render(run_dir, "paper", 1.5, 0.5)
    s = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert s["n_vehicles"] == 1 and s["vehicles"]["1"]["positions"] == 0
    assert s["min_inter_vehicle_m"] is None and s["min_vehicle_target_m"] is None
    assert s["radioactive"] is True
    assert any("never heard" in w for w in s["warnings"])


def test_summary_line_says_what_was_decided(run_dir: Path) -> None:
    s = summarize(load_run(run_dir), 1.5, 0.5)
    line = summary_line(s)
    assert line.startswith("decided RADIOACTIVE at 8.0 s (PFA <= 0.001, PMD <= 0.025)")
    assert "min inter-vehicle 3.00 m airborne" in line and "min vehicle-target 2.00 m" in line
    undecided = summary_line({**s, "decision": "pending", "pfa_bound": None, "min_vehicle_target_m": None})
    assert undecided.startswith("no decision (detection pending)") and "vehicle-target n/a" in undecided


def test_a_link_outage_leaves_a_hole_instead_of_made_up_positions(run_dir: Path) -> None:
    # MAV 1 is silent between t = 2 and t = 6 s (its last and next samples); nothing is interpolated between.
    write_tlog(run_dir / "vehicle-1.tlog", 1, silent=(2.0, 6.0))
    s = summarize(load_run(run_dir), 1.5, 0.5)
    assert s["vehicles"]["1"]["airborne_s"] == pytest.approx(6.0, abs=0.1)
    assert s["vehicles"]["1"]["max_heartbeat_gap_s"] == pytest.approx(4.0)
    assert s["vehicles"]["1"]["max_position_gap_s"] == pytest.approx(4.0)
    assert s["min_inter_vehicle_m"] == pytest.approx(3.0, abs=1e-6)
    # The target passes closest to MAV 1 at t = 5, inside the outage: the airborne minimum moves to
    # the outage's edge at t = 6, sqrt(1 + 4 + 1) m.
    assert s["min_vehicle_target_airborne_m"] == pytest.approx(math.sqrt(6.0), abs=1e-3)

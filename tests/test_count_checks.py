"""The ground station's own checks on count batches, and honest decisions when data is missing.

Forged batches (an outsider on the Zenoh network: seq+1 copies with more counts, zero-count copies,
future intervals, a flood) are refused by ``GroundStation.add_counts`` and counted by reason; the
lockstep runs under attack decide exactly as the same seed without it. Data that stops for longer
than ``detection.max_data_gap_s``, or a data link reported down, makes the deadline decision
"inconclusive", never "not_radioactive".
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterable
from pathlib import Path

import msgspec
import numpy as np
import pytest

from gcs.config import DeploymentConfig, load_config
from gcs.core.detection import DetectionModel
from gcs.core.fusion import LrtFusion
from gcs.core.station import LOG_PERIOD_S, RATE_BURST, GroundStation
from gcs.lockstep import LockstepResult, run_lockstep
from gcs.report.load import load_run
from gcs.report.summary import summarize, summary_line
from protocol.topics import CountBatch, Detection, TargetTrack, encode

ROOT = Path(__file__).resolve().parent.parent
HOT_SEED, COLD_SEED = 0, 1  # seeds whose runs decide early (sequential rule), in a few seconds of wall time
FLOOD = 100_000


@pytest.fixture(scope="module")
def cfg() -> DeploymentConfig:
    """configs/sim.toml with a brighter source (a = 5e4) and T = 20 s, so runs decide in seconds.

    The window opens at the team's first tick (``planner.window_opens = "team"``): the gaps below
    are placed on the clock of a window that opens then.
    """
    base = load_config(ROOT / "configs" / "sim.toml")
    return msgspec.structs.replace(
        base, detection=msgspec.structs.replace(base.detection, a=5e4, deadline_s=20.0),
        planner=msgspec.structs.replace(base.planner, window_opens="team"))


_baselines: dict[tuple[bool, int], LockstepResult] = {}


def _baseline(cfg: DeploymentConfig, hot: bool, seed: int) -> LockstepResult:
    """The run without any attack (cached: two tests compare with each)."""
    if (hot, seed) not in _baselines:
        _baselines[hot, seed] = run_lockstep(cfg, hot=hot, seed=seed, max_time_s=40.0)
    return _baselines[hot, seed]


class Wrapped(GroundStation):
    """A real station in a lockstep run, with what the network did to its inputs.

    ``forge(batch)`` gives the batches an outsider publishes after each genuine one; ``drop(batch)``
    says whether a genuine batch is lost on the way; ``link(t)`` is the data link's state the
    service would report at tick ``t``. Records each tick's ``Detection`` and every forged refusal.
    """

    def __init__(self, cfg: DeploymentConfig, *,
                 forge: Callable[[CountBatch], Iterable[CountBatch]] = lambda b: (),
                 drop: Callable[[CountBatch], bool] = lambda b: False,
                 link: Callable[[float], bool] = lambda t: True) -> None:
        super().__init__(cfg.station)
        self._forge, self._drop, self._link = forge, drop, link
        self.forged: dict[str, int] = {}
        self.detection: Detection | None = None

    def add_counts(self, batch: CountBatch) -> str:
        if self._drop(batch):
            return "dropped"
        got = super().add_counts(batch)
        assert got == "accepted", (got, batch)  # a genuine batch is never refused
        for f in self._forge(batch):
            why = super().add_counts(f)
            self.forged[why] = self.forged.get(why, 0) + 1
        return got

    def step(self, t: float, dt: float, streaming, active):
        self.data_link(self._link(t), t)
        out = super().step(t, dt, streaming, active)
        self.detection = out.detection
        return out


def _same_run(res: LockstepResult, base: LockstepResult) -> None:
    assert (res.decision, res.decided_at_s) == (base.decision, base.decided_at_s)
    np.testing.assert_array_equal(res.pos_enu, base.pos_enu)  # the station did exactly the same


# --------------------------------------------------------------------------- each reason, directly


def _hover(cfg: DeploymentConfig) -> dict[int, np.ndarray]:
    return {s: np.array([*cfg.scenario.spawns[k][:2], 2.5]) for k, s in enumerate(cfg.sysids)}


def _flown(cfg: DeploymentConfig, t: float = 100.0, seconds: float = 3.0) -> tuple[GroundStation, float]:
    """A station whose team hovered from ``t`` for ``seconds``; returns it and its time."""
    gs = GroundStation(cfg.station)
    pos, target = _hover(cfg), (5.0, -3.0, 0.0)
    now = t
    for k in range(round(seconds / 0.05)):
        now = t + 0.05 * k
        gs.observe_target(TargetTrack(t=now, pos_enu=target))
        for s, p in pos.items():
            gs.observe_vehicle(s, now, p, (0.0, 0.0, 0.0))
        gs.step(now, 0.05, cfg.sysids, cfg.sysids)
    return gs, now


def test_each_refusal_reason_is_counted_in_the_payload(cfg: DeploymentConfig) -> None:
    gs, now = _flown(cfg)
    chi = cfg.vehicles[0].cross_section_m2
    b = CountBatch(sysid=1, seq=10, t0=now - 1.0, t1=now - 0.9, counts=1, cross_section_m2=chi)
    assert gs.add_counts(b) == "accepted"
    # unknown_sysid: a vehicle outside the configured team.
    assert gs.add_counts(CountBatch(sysid=9, t0=now - 1.0, t1=now - 0.9)) == "unknown_sysid"
    # cross_section: stating another detector than the configured one; not stating one is fine.
    assert gs.add_counts(CountBatch(sysid=2, t0=now - 1.0, t1=now - 0.9, cross_section_m2=2 * chi)) \
        == "cross_section"
    assert gs.add_counts(CountBatch(sysid=2, t0=now - 1.0, t1=now - 0.9)) == "accepted"
    # future: ending beyond the station's time plus the clock tolerance.
    assert gs.add_counts(CountBatch(sysid=3, t0=now, t1=now + 0.6)) == "future"
    assert gs.add_counts(CountBatch(sysid=3, t0=now, t1=now + 0.4)) == "accepted"
    # overlap: a seq+1 copy of an accepted interval, or part of one; adjacent is fine.
    assert gs.add_counts(msgspec.structs.replace(b, seq=11, counts=40)) == "overlap"
    assert gs.add_counts(CountBatch(sysid=1, seq=11, t0=now - 0.95, t1=now - 0.85)) == "overlap"
    assert gs.add_counts(CountBatch(sysid=1, seq=11, t0=now - 0.9, t1=now - 0.8)) == "accepted"
    # rate: short intervals faster than the bucket refills; the burst passes, the rest not.
    e = now - 0.5  # after a pause: the bucket is full
    got = [gs.add_counts(CountBatch(sysid=1, seq=12 + k, t0=e + 1e-3 * k, t1=e + 1e-3 * (k + 1)))
           for k in range(20)]
    assert got == ["accepted"] * int(RATE_BURST) + ["rate"] * (20 - int(RATE_BURST))
    d = gs.step(now + 0.05, 0.05, cfg.sysids, cfg.sysids).detection
    assert {k: d.refused[k] for k in ("unknown_sysid", "cross_section", "future", "overlap", "rate")} == {
        "unknown_sysid": 1, "cross_section": 1, "future": 1, "overlap": 2, "rate": 15}
    assert d.data_link_up and d.decision == "pending"


def test_a_backlog_delivered_at_once_passes_the_rate_check(cfg: DeploymentConfig) -> None:
    # A network hiccup: 5 s of one detector's batches arrive in one tick. They cover the time
    # they cover, so the bucket (on batch time, not arrival time) lets all of them in.
    gs, now = _flown(cfg, seconds=6.0)
    t0 = now - 5.0
    got = {gs.add_counts(CountBatch(sysid=2, seq=k, t0=t0 + 0.1 * k, t1=t0 + 0.1 * (k + 1)))
           for k in range(50)}
    assert got == {"accepted"}


def test_a_refused_batch_changes_nothing_of_its_detector(cfg: DeploymentConfig) -> None:
    # Copies arriving before the genuine batches' successors must not spend their tokens.
    gs, now = _flown(cfg)
    t = now - 2.0
    for k in range(20):
        b = CountBatch(sysid=1, seq=k, t0=t + 0.1 * k, t1=t + 0.1 * (k + 1), counts=1)
        assert gs.add_counts(b) == "accepted"
        for _ in range(10):
            assert gs.add_counts(msgspec.structs.replace(b, seq=k + 1, counts=40)) == "overlap"


def test_before_any_time_every_batch_is_in_the_future(cfg: DeploymentConfig) -> None:
    gs = GroundStation(cfg.station)
    assert gs.add_counts(CountBatch(sysid=1, t0=0.0, t1=0.1)) == "future"


def test_refusals_are_logged_once_per_reason_per_period_with_the_running_count(
        cfg: DeploymentConfig, caplog: pytest.LogCaptureFixture) -> None:
    gs, now = _flown(cfg)
    with caplog.at_level(logging.WARNING, logger="gcs.core.station"):
        for k in range(1000):
            gs.add_counts(CountBatch(sysid=2, seq=k, t0=now + 5.0, t1=now + 5.1))
            gs.add_counts(CountBatch(sysid=7, seq=k, t0=now - 1.0, t1=now - 0.9))
        first = _refusal_lines(caplog)
        assert len(first) == 2
        assert "sysid 2 refused (future)" in first[0] and "1 refused" in first[0]
        assert "sysid 7 refused (unknown_sysid)" in first[1]
        # A period of station time later the next line gives the count so far.
        gs.step(now + LOG_PERIOD_S, 0.05, cfg.sysids, cfg.sysids)
        gs.add_counts(CountBatch(sysid=2, seq=0, t0=now + 50.0, t1=now + 50.1))
    lines = _refusal_lines(caplog)
    assert len(lines) == 3 and "sysid 2 refused (future)" in lines[-1] and "1001 refused" in lines[-1]


def _refusal_lines(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.name == "gcs.core.station" and "refused" in r.getMessage()]


# --------------------------------------------------------------------------- the attacks, in lockstep


def test_seq_plus_one_copies_with_40_counts_do_not_make_a_cold_target_radioactive(
        cfg: DeploymentConfig) -> None:
    base = _baseline(cfg, hot=False, seed=COLD_SEED)
    assert base.decision == "not_radioactive"

    def forge(b: CountBatch) -> list[CountBatch]:
        return [msgspec.structs.replace(b, seq=b.seq + 1, counts=40)]

    gs = Wrapped(cfg, forge=forge)
    res = run_lockstep(cfg, hot=False, seed=COLD_SEED, max_time_s=40.0, station=gs)
    _same_run(res, base)
    assert set(gs.forged) == {"overlap"}
    assert gs.detection is not None and gs.detection.refused["overlap"] == gs.forged["overlap"]


def test_zero_count_copies_and_future_batches_do_not_clear_a_hot_source(cfg: DeploymentConfig) -> None:
    base = _baseline(cfg, hot=True, seed=HOT_SEED)
    assert base.decision == "radioactive"

    def forge(b: CountBatch) -> list[CountBatch]:
        return [
            msgspec.structs.replace(b, counts=0),                                    # zero-count copy
            *(msgspec.structs.replace(b, seq=b.seq + k, counts=0) for k in (1, 2, 1000)),  # future seq
            CountBatch(sysid=b.sysid, seq=b.seq + 1, t0=b.t1, t1=b.t1 + 30.0),       # the rest of the window
            CountBatch(sysid=b.sysid, seq=b.seq + 5, t0=b.t1 + 1.0, t1=b.t1 + 1.1),  # a future interval
            CountBatch(sysid=b.sysid, seq=b.seq + 1, t0=b.t0 - 20.0, t1=b.t1),       # the window so far
        ]

    gs = Wrapped(cfg, forge=forge)
    res = run_lockstep(cfg, hot=True, seed=HOT_SEED, max_time_s=40.0, station=gs)
    _same_run(res, base)
    assert set(gs.forged) == {"overlap", "future"}
    assert gs.detection is not None and gs.detection.decision == "radioactive"
    assert {k: gs.detection.refused[k] for k in gs.forged} == gs.forged


def test_a_flood_of_forged_batches_leaves_the_decision_and_its_time(cfg: DeploymentConfig) -> None:
    base = _baseline(cfg, hot=True, seed=HOT_SEED)
    rng = np.random.default_rng(42)
    chi = cfg.vehicles[0].cross_section_m2
    sent = 0

    def forge(b: CountBatch) -> list[CountBatch]:
        nonlocal sent
        n = min(400, FLOOD - sent)
        sent += n
        kind = rng.integers(0, 5, n)
        seq = rng.integers(0, 2**40, n)
        counts = rng.choice([0, 40], n)
        shift = rng.uniform(0.0, 30.0, n)
        out = []
        for k, q, c, dt in zip(kind.tolist(), seq.tolist(), counts.tolist(), shift.tolist(), strict=True):
            if k == 0:    # a vehicle outside the team
                out.append(CountBatch(sysid=4 + q % 250, seq=q, t0=b.t0, t1=b.t1, counts=c))
            elif k == 1:  # another detector
                out.append(CountBatch(sysid=b.sysid, seq=q, t0=b.t1, t1=b.t1 + 0.1, counts=c,
                                      cross_section_m2=chi * (1.5 + dt)))
            elif k == 2:  # the future
                out.append(CountBatch(sysid=b.sysid, seq=q, t0=b.t1 + dt, t1=b.t1 + dt + 1.0, counts=c))
            elif k == 3:  # a replay under any seq, with any counts
                out.append(msgspec.structs.replace(b, seq=q, counts=c))
            else:         # the past, any length
                out.append(CountBatch(sysid=b.sysid, seq=q, t0=b.t0 - dt, t1=b.t1 - 0.01, counts=c))
        return out

    gs = Wrapped(cfg, forge=forge)
    res = run_lockstep(cfg, hot=True, seed=HOT_SEED, max_time_s=40.0, station=gs)
    assert sent == FLOOD
    assert res.decision == base.decision == "radioactive"
    assert res.decided_at_s is not None and base.decided_at_s is not None
    assert abs(res.decided_at_s - base.decided_at_s) <= 1.0
    assert sum(gs.forged.values()) == FLOOD and "accepted" not in gs.forged
    assert gs.detection is not None
    assert sum(gs.detection.refused[k] for k in gs.forged) == FLOOD


# --------------------------------------------------------------------------- missing data


def test_a_vehicle_whose_batches_stop_makes_the_deadline_decision_inconclusive(cfg: DeploymentConfig) -> None:
    # Without the gap the sequential rule clears the cold target early; with vehicle 2 silent for
    # 3 s (> max_data_gap_s = 2 s) that verdict is not given, and the deadline's is inconclusive.
    assert _baseline(cfg, hot=False, seed=COLD_SEED).decision == "not_radioactive"
    assert cfg.detection.max_data_gap_s == 2.0
    gs = Wrapped(cfg, drop=lambda b: b.sysid == 2 and 5.0 <= b.t0 < 8.0)
    res = run_lockstep(cfg, hot=False, seed=COLD_SEED, max_time_s=40.0, station=gs)
    assert res.decision == "inconclusive" and res.decided_at_s == cfg.detection.deadline_s
    assert gs.detection is not None
    assert gs.detection.reason == "detector data missing: vehicle 2 for 3.0 s"


def test_a_data_link_down_longer_than_the_tolerance_makes_it_inconclusive(cfg: DeploymentConfig) -> None:
    # The batches still arrive (lockstep has no router to lose), but the time the service said
    # the link was down counts as missing for every member.
    gs = Wrapped(cfg, link=lambda t: not 5.0 <= t < 8.0)
    res = run_lockstep(cfg, hot=False, seed=COLD_SEED, max_time_s=40.0, station=gs)
    assert res.decision == "inconclusive" and res.decided_at_s == cfg.detection.deadline_s
    assert gs.detection is not None and gs.detection.data_link_up
    reason = gs.detection.reason or ""
    assert reason.startswith("detector data missing: vehicle 1 for 3.0 s, vehicle 2 for 3.0 s, vehicle 3")
    assert reason.endswith("(data link down for 3.0 s)")


def test_the_payload_says_when_the_data_link_is_down(cfg: DeploymentConfig) -> None:
    gs, now = _flown(cfg)
    gs.data_link(False, now)
    assert not gs.step(now + 0.05, 0.05, cfg.sysids, cfg.sysids).detection.data_link_up
    gs.data_link(True, now + 0.1)
    assert gs.step(now + 0.15, 0.05, cfg.sysids, cfg.sysids).detection.data_link_up


def test_an_early_radioactive_on_genuine_data_stays_when_a_vehicle_falls_silent(
        cfg: DeploymentConfig) -> None:
    gs = Wrapped(cfg, drop=lambda b: b.sysid == 2 and b.t0 >= 3.0)
    res = run_lockstep(cfg, hot=True, seed=HOT_SEED, max_time_s=40.0, station=gs)
    assert res.decision == "radioactive" and res.decided_at_s is not None
    assert res.decided_at_s < cfg.detection.deadline_s


def _fed(fusion: LrtFusion, sysids: Iterable[int], t0: float, t1: float) -> None:
    for k in range(round((t1 - t0) / 0.1)):
        for s in sysids:
            b = CountBatch(sysid=s, seq=round(t0 * 10) + k, t0=t0 + 0.1 * k, t1=t0 + 0.1 * (k + 1))
            fusion.add_batch(b, 2.0)


def test_a_vehicle_out_of_the_team_owes_no_data() -> None:
    model = DetectionModel()
    left = LrtFusion(model, 10.0, start_s=0.0, max_gap_s=2.0)
    left.expect([1, 2], 0.0)
    _fed(left, [1, 2], 0.0, 3.0)
    left.expect([1], 3.0)     # vehicle 2 lost: it leaves the team ...
    _fed(left, [1], 3.0, 7.0)
    left.expect([1, 2], 7.0)  # ... and is back
    _fed(left, [1, 2], 7.0, 10.0)
    r = left.report(10.0)
    # Decided on what the data says (too little at these SNRs), not on missing data.
    assert left.missing(10.0) == [] and r.reason.startswith("infeasible: not enough information")
    # The same silence while still in the team is missing data.
    stayed = LrtFusion(model, 10.0, start_s=0.0, max_gap_s=2.0)
    stayed.expect([1, 2], 0.0)
    _fed(stayed, [1, 2], 0.0, 3.0)
    _fed(stayed, [1], 3.0, 7.0)
    _fed(stayed, [1, 2], 7.0, 10.0)
    s = stayed.report(10.0)
    assert s.decision == "inconclusive" and s.reason == "detector data missing: vehicle 2 for 4.0 s"
    assert stayed.missing(10.0) == [(2, pytest.approx(4.0))]


def test_a_gap_still_open_at_the_deadline_counts() -> None:
    fusion = LrtFusion(DetectionModel(), 10.0, start_s=0.0, max_gap_s=2.0)
    fusion.expect([1, 2], 0.0)
    _fed(fusion, [1, 2], 0.0, 7.5)
    _fed(fusion, [1], 7.5, 10.0)
    s = fusion.report(10.0)
    assert s.decision == "inconclusive" and "vehicle 2 for 2.5 s" in s.reason
    assert s.to_detection().reason == s.reason


def test_the_summary_reports_refusals_the_data_link_and_an_inconclusive_decision(tmp_path: Path) -> None:
    (tmp_path / "vehicle-1.tlog").write_bytes(b"")
    key = "radswarm/default/detection"
    lines = []
    for k in range(11):
        up = not 3 <= k < 6
        end = k == 10
        det = Detection(t=1000.0 + k, elapsed_s=float(k), deadline_s=10.0, data_link_up=up,
                        refused={"overlap": 3 * k, "rate": k},
                        decision="inconclusive" if end else "pending", decided_at_s=10.0 if end else None,
                        reason="detector data missing: vehicle 1 for 3.0 s" if end else None)
        lines.append(json.dumps({"t": 1000.0 + k, "key": key, "payload": json.loads(encode(det))}))
    (tmp_path / "zenoh.jsonl").write_text("\n".join(lines) + "\n")
    s = summarize(load_run(tmp_path), 1.5, 0.5)
    assert s["decision"] == "inconclusive" and s["radioactive"] is None
    assert s["decision_reason"] == "detector data missing: vehicle 1 for 3.0 s"
    assert s["refused_batches"] == {"overlap": 30, "rate": 10}
    assert s["data_link_up"] is True and s["data_link_losses"] == 1
    assert s["data_link_down_s"] == pytest.approx(3.0)
    assert summary_line(s).startswith("INCONCLUSIVE at 10.0 s (detector data missing: vehicle 1 for 3.0 s)")


@pytest.mark.parametrize("policy", ["continue", "hold"])
def test_without_data_the_team_keeps_its_formation_or_holds_as_configured(cfg: DeploymentConfig,
                                                                          policy: str) -> None:
    """safety.on_data_loss: "continue" keeps flying the last formation, "hold" stops where it was."""
    c = msgspec.structs.replace(cfg, safety=msgspec.structs.replace(cfg.safety, on_data_loss=policy))
    down = (8.0, 12.0)
    gs = Wrapped(c, link=lambda t: not down[0] <= t < down[1])
    res = run_lockstep(c, hot=False, seed=COLD_SEED, max_time_s=14.0, stop_at_decision=False, station=gs)
    # Stopping from the formation's speed takes the first seconds; then it stays put.
    k0, k1 = np.searchsorted(res.t, down[0] + 2.5), np.searchsorted(res.t, down[1])
    spread = np.linalg.norm(res.pos_enu[k1] - res.pos_enu[k0], axis=1)
    if policy == "hold":
        assert spread.max() < 0.05, spread   # every vehicle stopped where it was
    else:
        assert spread.max() > 0.05, spread   # still flying its place around the carried-on target
    assert res.min_inter_vehicle_m >= c.safety.d1_m and res.min_vehicle_target_m >= c.safety.d2_m

"""gcs/service/loop.py pieces that need no process: the setpoint cadence."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.service.loop import SendCadence


def _sends(setpoint_hz: float, ticks: np.ndarray) -> np.ndarray:
    cadence = SendCadence(setpoint_hz, 0.01)
    return np.array([t for t in ticks if cadence.due(float(t))])


@pytest.mark.parametrize("setpoint_hz", [100.0, 50.0, 30.0, 7.0, 2.5])
def test_the_stream_averages_the_setpoint_rate(setpoint_hz: float) -> None:
    rng = np.random.default_rng(3)
    # A 100 Hz loop over 20 s whose ticks wake up to 3 ms late.
    ticks = 100.0 + np.arange(2000) * 0.01 + rng.uniform(0.0, 0.003, 2000)
    sent = _sends(setpoint_hz, ticks)
    assert len(sent) == pytest.approx(20.0 * setpoint_hz, abs=1.5)
    # Evenly spread: no gap longer than one loop tick beyond the setpoint period.
    assert np.diff(sent).max() <= 1.0 / setpoint_hz + 0.01 + 0.003


def test_at_the_loop_rate_every_tick_sends() -> None:
    ticks = np.arange(500) * 0.01
    assert len(_sends(100.0, ticks)) == 500


def test_after_a_stall_the_cadence_restarts_instead_of_bursting() -> None:
    ticks = np.concatenate([np.arange(100) * 0.01, 5.0 + np.arange(100) * 0.01])  # 4 s without ticks
    sent = _sends(20.0, ticks)
    after = sent[sent >= 5.0]
    assert after[0] == 5.0 and np.diff(after).min() >= 0.05 - 1e-9

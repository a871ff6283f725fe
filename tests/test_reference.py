"""Nonlinear reference optimum (eq. 3) with nlopt SLSQP multistart."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.core.detection import DetectionModel, static_bound
from gcs.core.reference import constraint_violation, optimal_formation

MODEL = DetectionModel()


def test_single_detector_sits_at_d2() -> None:
    res = optimal_formation(1, 100.0, 1.5, 0.5, None, MODEL, starts=3)
    assert res.distances_m[0] == pytest.approx(0.5, abs=1e-6)
    assert res.pmd_bound == pytest.approx(
        static_bound(MODEL.mu([0.5]), MODEL.beta_cps, 100.0, MODEL.alpha).pmd_bound, rel=1e-6)


def test_three_detectors_one_close_two_trailing_and_deterministic() -> None:
    a = optimal_formation(3, 100.0, 1.5, 0.5, None, MODEL, starts=6, seed=3)
    b = optimal_formation(3, 100.0, 1.5, 0.5, None, MODEL, starts=6, seed=3)
    np.testing.assert_array_equal(a.offsets_enu, b.offsets_enu)
    d = np.sort(a.distances_m)
    assert d[0] == pytest.approx(0.5, abs=1e-5)
    assert d[1] == pytest.approx(d[2], rel=1e-4) and d[1] > 1.0
    assert a.violation_m <= 1e-7
    assert constraint_violation(a.offsets_enu, 1.5, 0.5, None) <= 1e-7
    # It beats the symmetric formation at the same constraints (all three on a ring of radius
    # d1/sqrt(3), 120 degrees apart).
    sym = static_bound(MODEL.mu(np.full(3, 1.5 / np.sqrt(3))), MODEL.beta_cps, 100.0, MODEL.alpha)
    assert a.pmd_bound < sym.pmd_bound


def test_altitude_floor_is_respected() -> None:
    res = optimal_formation(4, 50.0, 1.5, 0.5, 0.5, MODEL, starts=4)
    assert np.all(res.offsets_enu[:, 2] >= 0.5 - 1e-7)
    assert res.bound.feasible and 0 < res.pmd_bound < 1


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="vehicles"):
        optimal_formation(0, 100.0)
    with pytest.raises(ValueError, match="deadline"):
        optimal_formation(3, -1.0)
    with pytest.raises(ValueError, match="floor"):
        optimal_formation(3, 100.0, h_m=-0.5)

"""Simulated radiation counters (paper eq. 1), vectorised over N detectors.

A detector of cross-section χ (m²) at distance d (m) from a source of intensity a
counts as a Poisson process of rate

    λ(t) = β + χ a / (2χ + d(t)²)      counts/s                          (1)

(β the background; with the source absent, ``--cold``, λ = β). Counts over a batch
interval [t0, t1] are Poisson with mean Λ = ∫ λ dt taken along the true continuous
trajectory: ``DetectorBank.accumulate`` adds the trapezoid of λ over each physics
step, so Λ is a second-order quadrature at physics rate, not a per-batch midpoint
guess, and ``DetectorBank.close_batch`` draws Poisson(Λ) from a seeded Generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocol.topics import CountBatch

__all__ = ["DetectorBank", "DetectorModel", "count_rate", "snr_mu"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DetectorModel:
    """Detector and source of eq. (1); defaults from the paper (§III).

    chi_m2: cross-section χ, m². beta_cps: background β, counts/s. a: source intensity
    (paper units, ≈ 5 µCi Cf-252 at 1.7e4). hot: source present (False is ``--cold``).
    batch_hz: count batches per second.
    """

    chi_m2: float = 2.77e-6
    beta_cps: float = 0.00583
    a: float = 1.7e4
    hot: bool = True
    batch_hz: float = 10.0

    def __post_init__(self) -> None:
        for key in ("chi_m2", "beta_cps", "batch_hz"):
            v = getattr(self, key)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"DetectorModel.{key} = {v!r}: must be finite and > 0")
        if not (np.isfinite(self.a) and self.a >= 0):
            raise ValueError(f"DetectorModel.a = {self.a!r}: must be finite and >= 0")


def count_rate(d2_m2: ArrayLike, model: DetectorModel) -> FloatArray:
    """λ of eq. (1), counts/s, at squared detector–source distances ``d2_m2`` (m²)."""
    d2 = np.asarray(d2_m2, dtype=float)
    if not model.hot:
        return np.full(d2.shape, model.beta_cps)
    return model.beta_cps + model.chi_m2 * model.a / (2.0 * model.chi_m2 + d2)


def snr_mu(d2_m2: ArrayLike, model: DetectorModel) -> FloatArray:
    """SNR μ = 1 + ν/β of eq. (2c) at squared distances ``d2_m2`` (m²), source present."""
    d2 = np.asarray(d2_m2, dtype=float)
    return 1.0 + model.chi_m2 * model.a / (model.beta_cps * (2.0 * model.chi_m2 + d2))


class DetectorBank:
    """N detectors integrating Λ = ∫ λ dt and emitting sequenced ``CountBatch`` es.

    Parameters
    ----------
    sysids : (N,) sysid of each detector's vehicle (batches carry it).
    model : the detector and source.
    rng : the seeded Generator the Poisson draws come from.
    """

    def __init__(self, sysids: ArrayLike, model: DetectorModel, rng: np.random.Generator) -> None:
        self.model = model
        self.sysids = np.asarray(sysids, dtype=int)
        self._rng = rng
        n = len(self.sysids)
        self._lam = np.zeros(n)
        self._seq = np.zeros(n, dtype=int)
        self._rate_prev: FloatArray | None = None

    @property
    def expected(self) -> FloatArray:
        """Λ accumulated in the open batch, (N,) counts."""
        return self._lam.copy()

    def reset_rate(self, d2_m2: ArrayLike) -> None:
        """Start the trapezoid at squared distances ``d2_m2`` (m²) without adding counts."""
        self._rate_prev = count_rate(d2_m2, self.model)

    def accumulate(self, d2_m2: ArrayLike, dt: float) -> None:
        """Add the trapezoid of λ over a step of ``dt`` s that ends at squared distances ``d2_m2``."""
        rate = count_rate(d2_m2, self.model)
        prev = rate if self._rate_prev is None else self._rate_prev
        self._lam += (0.5 * dt) * (prev + rate)
        self._rate_prev = rate

    def accumulate_samples(self, d2_m2: ArrayLike, dt: float) -> None:
        """``accumulate`` for K consecutive steps at once: ``d2_m2`` (K, N) at the K step ends.

        The same trapezoid sums, taken in one vectorised pass (the lockstep buffers a batch).
        """
        rate = count_rate(d2_m2, self.model)
        prev = rate[0] if self._rate_prev is None else self._rate_prev
        self._lam += dt * (0.5 * prev + rate[:-1].sum(axis=0) + 0.5 * rate[-1])
        self._rate_prev = rate[-1]

    def close_batch(self, t0: float, t1: float) -> list[CountBatch]:
        """Draw every detector's counts for [t0, t1] s from Poisson(Λ) and open the next batch."""
        counts = self._rng.poisson(self._lam)
        out = [CountBatch(sysid=int(s), seq=int(q), t0=t0, t1=t1, counts=int(c),
                          cross_section_m2=self.model.chi_m2)
               for s, q, c in zip(self.sysids, self._seq, counts, strict=True)]
        self._seq += 1
        self._lam[:] = 0.0
        return out

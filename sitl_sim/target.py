"""The moving target (paper §V, Fig. 5): a ground vehicle on z = 0, ENU metres, seconds.

Two kinds of path, from ``protocol.world.TargetSpec``:

- unicycle phases, each a constant speed v and turn rate ω (counter-clockwise
  positive) for a duration, from ``start``/``heading_rad``. Integrated in closed
  form: with θ(τ) = θ_k + ω τ inside phase k,

      x(τ) = x_k + v τ sinc(ω τ / 2) cos(θ_k + ω τ / 2)
      y(τ) = y_k + v τ sinc(ω τ / 2) sin(θ_k + ω τ / 2),   sinc(u) = sin(u)/u,

  which is exact and has no 1/ω singularity for straight phases. After a
  last phase of finite duration the target stops.
- waypoints ``[t_s, x_m, y_m]`` followed piecewise linearly in time; before the
  first and after the last it stands still.

Before t = 0 the target stands at its start. ``TargetPath`` is pure.
"""

from __future__ import annotations

import bisect
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocol.world import TargetSpec

__all__ = ["TargetPath"]

FloatArray = NDArray[np.float64]


def _sinc(u: float) -> float:
    return 1.0 if abs(u) < 1e-9 else math.sin(u) / u


class TargetPath:
    """Closed-form target trajectory of a ``TargetSpec``."""

    def __init__(self, spec: TargetSpec) -> None:
        self.spec = spec
        self._waypoints = np.asarray(spec.waypoints, dtype=float).reshape(-1, 3)
        if not spec.phases and len(self._waypoints) == 0:
            raise ValueError("target spec has neither phases nor waypoints")
        # knots: start time, x, y, heading, speed, turn rate of every phase
        knots = []
        t, x, y, th = 0.0, float(spec.start[0]), float(spec.start[1]), float(spec.heading_rad)
        for ph in spec.phases:
            knots.append((t, x, y, th, ph.speed_m_s, ph.turn_rate_rad_s))
            if math.isinf(ph.duration_s):
                break
            x, y, th = self._advance(x, y, th, ph.speed_m_s, ph.turn_rate_rad_s, ph.duration_s)
            t += ph.duration_s
        else:
            if spec.phases:
                knots.append((t, x, y, th, 0.0, 0.0))
        self._knots = knots
        self._knot_t = [k[0] for k in knots]
        self._knot_arr = np.asarray(knots, dtype=float).reshape(-1, 6)

    @staticmethod
    def _advance(x: float, y: float, th: float, v: float, w: float, tau: float
                 ) -> tuple[float, float, float]:
        half = 0.5 * w * tau
        s = v * tau * _sinc(half)
        return x + s * math.cos(th + half), y + s * math.sin(th + half), th + w * tau

    def state(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Position (3,) m and velocity (3,) m/s, ENU, at time ``t`` s (z = 0)."""
        x, y, vx, vy = self._state_xy(float(t))
        return np.array([x, y, 0.0]), np.array([vx, vy, 0.0])

    def position_xy(self, t: float) -> tuple[float, float]:
        """(x, y) m at ``t`` s; the cheap scalar path the detectors call at physics rate."""
        x, y, _, _ = self._state_xy(float(t))
        return x, y

    def positions_xy(self, t: ArrayLike) -> FloatArray:
        """(x, y) m at times ``t`` (K,) s, (K, 2): ``position_xy`` for a run of times at once."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        if not self._knots:
            wp = self._waypoints
            # np.interp holds the end values outside the waypoint times, as the path does
            return np.stack([np.interp(ts, wp[:, 0], wp[:, 1]), np.interp(ts, wp[:, 0], wp[:, 2])], axis=1)
        knots = self._knot_arr
        kn = knots[np.maximum(np.searchsorted(knots[:, 0], ts, side="right") - 1, 0)]
        tau = np.maximum(ts - kn[:, 0], 0.0)
        half = 0.5 * kn[:, 5] * tau
        # v τ sinc(ω τ / 2) = v sin(ω τ / 2) / (ω / 2), and v τ where ω τ is ~0
        small = np.abs(half) < 1e-9
        speed = np.where(ts < 0.0, 0.0, kn[:, 4])
        s = speed * np.where(small, tau, np.sin(half) / np.where(small, 1.0, 0.5 * kn[:, 5]))
        th = kn[:, 3] + half
        out = np.empty((len(ts), 2))
        out[:, 0] = kn[:, 1] + s * np.cos(th)
        out[:, 1] = kn[:, 2] + s * np.sin(th)
        return out

    def states(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Positions (K, 3) and velocities (K, 3) at times ``t`` (K,)."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.array([self._state_xy(float(ti)) for ti in ts]).reshape(-1, 4)
        z = np.zeros(len(ts))
        return (np.stack([out[:, 0], out[:, 1], z], axis=1),
                np.stack([out[:, 2], out[:, 3], z], axis=1))

    def heading(self, t: float) -> float:
        """Heading (rad, ENU, from east counter-clockwise) at ``t`` s; for waypoints, of the segment."""
        if self._knots:
            k = self._knots[self._index(t)]
            return k[3] + k[5] * max(t - k[0], 0.0)
        _, _, vx, vy = self._state_xy(t)
        return math.atan2(vy, vx)

    def _index(self, t: float) -> int:
        return max(bisect.bisect_right(self._knot_t, t) - 1, 0)

    def _state_xy(self, t: float) -> tuple[float, float, float, float]:
        if not self._knots:
            return self._waypoint_state(t)
        k0, x0, y0, th0, v, w = self._knots[self._index(t)]
        tau = max(t - k0, 0.0)
        if t < 0.0:
            v = 0.0
        x, y, th = self._advance(x0, y0, th0, v, w, tau)
        return x, y, v * math.cos(th), v * math.sin(th)

    def _waypoint_state(self, t: float) -> tuple[float, float, float, float]:
        wp = self._waypoints
        ts = wp[:, 0]
        if t <= ts[0] or len(ts) == 1:
            return float(wp[0, 1]), float(wp[0, 2]), 0.0, 0.0
        if t >= ts[-1]:
            return float(wp[-1, 1]), float(wp[-1, 2]), 0.0, 0.0
        i = int(np.searchsorted(ts, t, side="right")) - 1
        dt = ts[i + 1] - ts[i]
        a = (t - ts[i]) / dt
        vx = (wp[i + 1, 1] - wp[i, 1]) / dt
        vy = (wp[i + 1, 2] - wp[i, 2]) / dt
        return (float(wp[i, 1] + a * (wp[i + 1, 1] - wp[i, 1])),
                float(wp[i, 2] + a * (wp[i + 1, 2] - wp[i, 2])), float(vx), float(vy))

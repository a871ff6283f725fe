"""What a campaign seed randomises: a pure function from the seed to a frozen ``Draw``.

A Monte-Carlo campaign (``gcs campaign``) flies one lockstep run per seed. Besides the
simulator's own randomness (the Poisson counts, ``SimConfig.seed``), each seed draws the
scenario it is flown in, every value recorded in the run's row:

- **hot or cold**: ``is_hot(seed, F)`` is 1 for the seeds where ``floor((seed + 1) F)`` steps
  over ``floor(seed F)`` (a Beatty sequence, exact in rational arithmetic): any run of
  consecutive seeds holds the fraction F of hot ones to within one, so a campaign of N seeds
  has round(N F) hot runs give or take one, and extending it keeps the seeds it had;
- **spawn jitter**: each vehicle's spawn point moves by a uniform draw in a horizontal disc of
  ``spawn_jitter_m``; a draw that would leave the workspace, come within
  ``obstacle_clearance_m`` of an obstacle or within ``min_separation_m`` of a vehicle placed
  before is drawn again (at most ``_SPAWN_TRIES`` times, then that vehicle stays at its
  unmoved spawn point, which keeps the rules), so the spawns stay apart by more than d1;
- **the target's start pose and phase timing**: ``target_t0_s``, uniform in
  ``[0, target_t0_max_s]``, is how far the target has already travelled along its path when
  the run starts (``SimConfig.target_t0_s``): it starts further along, turned as the path
  turns there, and reaches each phase change that much earlier; ``target_shift_enu``, uniform in
  a disc of ``target_shift_m``, moves the whole path (the paper's path keeps 1.4 m from every
  box, so the default 0.25 m keeps more than 1.1 m; a shift of the phase durations instead
  brought it within 0.5 m of one);
- **track noise**: the target track the station receives carries Gaussian noise of
  ``track_noise_m`` (m) on x and y, drawn from ``track_noise_seed``.

The draws come from ``numpy.random.SeedSequence([seed, _STREAM])``, a stream of its own: they
do not share numbers with the simulator's generators, which are children of
``SeedSequence(seed)``. Pure: no I/O, and the same arguments give the same ``Draw``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from protocol.world import Scenario

__all__ = ["Draw", "DrawParams", "draw", "is_hot"]

_STREAM = 0x63616D70  # "camp": the campaign's draws, apart from the simulator's streams
_SPAWN_TRIES = 200
_CLEARANCE_HEIGHTS_M = (0.1, 0.5, 1.5)  # where a spawn's clearance is checked (as sitl_sim's grid)


@dataclass(frozen=True)
class DrawParams:
    """The spreads of a campaign's draws (module docstring); part of the campaign's identity.

    Attributes
    ----------
    spawn_jitter_m : float
        Radius (m) of the disc each spawn point moves in.
    target_t0_max_s : float
        Longest start-time offset (s) of the target along its path.
    target_shift_m : float
        Radius (m) of the disc the target's whole path moves in.
    track_noise_m : float
        Sigma (m) of the Gaussian noise on the track's x and y the station receives.
    """

    spawn_jitter_m: float = 0.5
    target_t0_max_s: float = 4.0
    target_shift_m: float = 0.25
    track_noise_m: float = 0.05

    def __post_init__(self) -> None:
        for name in ("spawn_jitter_m", "target_t0_max_s", "target_shift_m", "track_noise_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"DrawParams.{name} = {v!r}: must be a finite number >= 0")


@dataclass(frozen=True)
class Draw:
    """Everything seed ``seed`` randomised in its run's scenario (module docstring).

    Attributes
    ----------
    seed : int
        The run's seed (also the simulator's).
    hot : bool
        Whether the target carries the source.
    spawn_offsets_enu : tuple of (dx, dy, dz)
        How far (m, ENU) each vehicle's spawn point moved, in sysid order (dz = 0).
    spawns_enu : tuple of (x, y, z)
        The moved spawn points, m ENU.
    spawn_redraws : int
        Draws refused (workspace, obstacle or separation) before the spawns were placed.
    target_t0_s : float
        Time (s) the target has travelled along its path at the start.
    target_shift_enu : (dx, dy)
        How far (m) the target's path moved.
    track_noise_m : float
        Sigma (m) of the noise on the track's x and y.
    track_noise_seed : int
        Seed of that noise's generator.
    """

    seed: int
    hot: bool
    spawn_offsets_enu: tuple[tuple[float, float, float], ...]
    spawns_enu: tuple[tuple[float, float, float], ...]
    spawn_redraws: int
    target_t0_s: float
    target_shift_enu: tuple[float, float]
    track_noise_m: float
    track_noise_seed: int

    def to_json(self) -> dict[str, Any]:
        """Plain JSON data (lists for tuples)."""
        def plain(v: Any) -> Any:
            return [plain(x) for x in v] if isinstance(v, tuple | list) else v

        return {k: plain(v) for k, v in asdict(self).items()}


def is_hot(seed: int, hot_fraction: float) -> bool:
    """Whether seed ``seed`` flies a hot target at hot fraction F = ``hot_fraction`` in [0, 1].

    ``floor((seed + 1) F) - floor(seed F) == 1``, in exact rational arithmetic on F's decimal
    form (0.1 is 1/10, not the float nearest it): F = 0 makes every seed cold, F = 1 every one hot.
    """
    if not (isinstance(seed, int) and seed >= 0):
        raise ValueError(f"seed = {seed!r}: must be an int >= 0")
    if not (isinstance(hot_fraction, int | float) and 0.0 <= hot_fraction <= 1.0):
        raise ValueError(f"hot_fraction = {hot_fraction!r}: must be in [0, 1]")
    f = Fraction(repr(float(hot_fraction)))
    return math.floor((seed + 1) * f) - math.floor(seed * f) == 1


def _disc(rng: np.random.Generator, radius: float) -> tuple[float, float]:
    """A point uniform in the disc of ``radius`` about the origin."""
    r = radius * math.sqrt(float(rng.random()))
    a = 2.0 * math.pi * float(rng.random())
    return r * math.cos(a), r * math.sin(a)


def _spawn_ok(p: np.ndarray, placed: list[np.ndarray], scenario: Scenario, min_sep: float,
              clearance: float) -> bool:
    if not scenario.workspace.contains(p):
        return False
    if scenario.obstacles:
        pts = p + np.array([[0.0, 0.0, z] for z in _CLEARANCE_HEIGHTS_M])
        if float(np.min(scenario.obstacle_distance(pts))) <= clearance:
            return False
    return all(float(np.linalg.norm(p - q)) > min_sep for q in placed)


def draw(seed: int, *, hot_fraction: float, base_spawns_enu: ArrayLike, scenario: Scenario,
         min_separation_m: float, params: DrawParams | None = None,
         obstacle_clearance_m: float = 0.65) -> Draw:
    """The scenario draws of seed ``seed`` (module docstring).

    Parameters
    ----------
    seed : int
        The run's seed, >= 0.
    hot_fraction : float
        Share F of hot seeds, in [0, 1] (``is_hot``).
    base_spawns_enu : array (N, 3)
        The unmoved spawn points, m ENU (``gcs.lockstep.base_spawns``).
    scenario : Scenario
        The world the spawns must fit in (workspace, obstacles).
    min_separation_m : float
        Moved spawns keep strictly more than this apart (at least d1).
    params : DrawParams, optional
        The spreads; default ``DrawParams()``.
    obstacle_clearance_m : float
        Least distance (m) of a moved spawn from any obstacle (a vehicle's body radius and a margin).

    Raises
    ------
    ValueError
        A bad argument, or unmoved spawns that break the rules themselves (nothing to fall back to).
    """
    params = params or DrawParams()
    hot = is_hot(seed, hot_fraction)
    base = np.asarray(base_spawns_enu, dtype=float)
    if base.ndim != 2 or base.shape[1] != 3 or not np.all(np.isfinite(base)):
        raise ValueError(f"base_spawns_enu: need finite (N, 3) points, got shape {base.shape}")
    if not (math.isfinite(min_separation_m) and min_separation_m >= 0):
        raise ValueError(f"min_separation_m = {min_separation_m!r}: must be finite and >= 0")
    spawn_ss, target_ss, noise_ss = np.random.SeedSequence([seed, _STREAM]).spawn(3)
    rng = np.random.default_rng(spawn_ss)
    placed: list[np.ndarray] = []
    redraws = 0
    for k, b in enumerate(base):
        for _ in range(_SPAWN_TRIES):
            dx, dy = _disc(rng, params.spawn_jitter_m)
            p = b + np.array([dx, dy, 0.0])
            if _spawn_ok(p, placed, scenario, min_separation_m, obstacle_clearance_m):
                break
            redraws += 1
        else:
            p = b.copy()
            if not _spawn_ok(p, placed, scenario, min_separation_m, obstacle_clearance_m):
                raise ValueError(f"spawn {k} at {b.tolist()} breaks the rules unmoved: more than "
                                 f"{min_separation_m} m from the others, {obstacle_clearance_m} m from "
                                 "obstacles, inside the workspace")
        placed.append(p)
    trng = np.random.default_rng(target_ss)
    t0 = float(trng.uniform(0.0, params.target_t0_max_s)) if params.target_t0_max_s > 0 else 0.0
    shift = _disc(trng, params.target_shift_m)
    spawns = tuple((float(p[0]), float(p[1]), float(p[2])) for p in placed)
    offsets = tuple((float(p[0] - b[0]), float(p[1] - b[1]), float(p[2] - b[2]))
                    for p, b in zip(placed, base, strict=True))
    return Draw(seed=seed, hot=hot, spawn_offsets_enu=offsets, spawns_enu=spawns, spawn_redraws=redraws,
                target_t0_s=t0, target_shift_enu=(float(shift[0]), float(shift[1])),
                track_noise_m=float(params.track_noise_m),
                track_noise_seed=int(noise_ss.generate_state(1)[0]))

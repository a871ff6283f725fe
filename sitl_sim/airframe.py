"""Airframes as data: mass, inertia, rotor geometry and limits, drag and controller gains.

An airframe is a TOML file (SI units, FLU body frame)::

    name = "firefly"
    mass_kg = 1.56779
    inertia_kg_m2 = [0.0347563, 0.0458929, 0.0977]   # principal moments (diagonal J)
    arm_length_m = 0.215              # centre to rotor axis
    rotor_thrust_min_n = 0.0          # per rotor, idle
    rotor_thrust_max_n = 9.0          # per rotor
    moment_coeff_m = 0.016            # rotor drag torque per newton of thrust
    motor_tau_s = 0.0125              # first-order motor lag
    drag_n_s_m = [0.26, 0.26, 0.05]   # linear drag on the ENU velocity (x, y, z), N per m/s
    max_tilt_rad = 0.785              # controller tilt limit
    body_radius_m = 0.35              # for obstacle contact
    [gains]                           # eq. (10); per axis
    k_x = [6.0, 6.0, 6.0]
    k_v = [4.7, 4.7, 4.7]
    k_R = [3.0, 3.0, 0.15]
    k_Omega = [0.52, 0.52, 0.18]

The default ``firefly`` is the AscTec Firefly class the paper flies: m and J are the
RotorS values. RotorS models six rotors with motor constant 8.54858e-6 N s² and
838 rad/s maximum (6.0 N each, 36 N in all); as a quadrotor the same 36 N total
gives 9 N per rotor. Its rotor-drag coefficient 8.06428e-5 N s/m per rad/s at
the hover speed (about 545 rad/s) over six rotors gives the 0.26 N s/m in-plane
drag. The motor lag is RotorS's spin-up time constant. The gains are those of the
paper's code; they meet the tracking tests with this model (tests/test_sitl_controller.py)
because the controller feeds forward the modelled drag, see ``sitl_sim.controller``.

Rotors are in X configuration: rotor k sits at 45° + 90° k from the body x axis
(front-left, back-left, back-right, front-right) and the spin alternates, so that
``allocation`` maps the four rotor thrusts to (total thrust, roll, pitch, yaw moment).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path

import msgspec
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Airframe",
    "AirframeError",
    "Gains",
    "builtin_airframes",
    "load_airframe",
    "parse_airframe",
]

Vec3 = tuple[float, float, float]


class AirframeError(ValueError):
    """An airframe file that does not parse or breaks a rule."""


@dataclass(frozen=True)
class Gains:
    """Geometric-controller gains of eq. (10), per axis.

    ``k_x`` (N/m) and ``k_v`` (N s/m) act on ENU position and velocity errors;
    ``k_R`` (N m/rad) and ``k_Omega`` (N m s/rad) on the FLU attitude and rate errors.
    """

    k_x: Vec3 = (6.0, 6.0, 6.0)
    k_v: Vec3 = (4.7, 4.7, 4.7)
    k_R: Vec3 = (3.0, 3.0, 0.15)  # noqa: N815 (the paper's symbols)
    k_Omega: Vec3 = (0.52, 0.52, 0.18)  # noqa: N815

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if len(v) != 3 or not all(math.isfinite(x) and x > 0 for x in v):
                raise AirframeError(f"gains.{f.name} = {list(v)!r}: need three finite values > 0")


@dataclass(frozen=True)
class Airframe:
    """A quadrotor airframe (SI, FLU body). See the module docstring for the fields."""

    name: str = "firefly"
    mass_kg: float = 1.56779
    inertia_kg_m2: Vec3 = (0.0347563, 0.0458929, 0.0977)
    arm_length_m: float = 0.215
    rotor_thrust_min_n: float = 0.0
    rotor_thrust_max_n: float = 9.0
    moment_coeff_m: float = 0.016
    motor_tau_s: float = 0.0125
    drag_n_s_m: Vec3 = (0.26, 0.26, 0.05)
    max_tilt_rad: float = math.pi / 4
    body_radius_m: float = 0.35
    gains: Gains = field(default_factory=Gains)
    gravity_m_s2: float = 9.80665

    def __post_init__(self) -> None:
        def fail(key: str, value: object, rule: str) -> None:
            raise AirframeError(f"airframe {self.name!r}: {key} = {value!r}: {rule}")

        for key in ("mass_kg", "arm_length_m", "rotor_thrust_max_n", "moment_coeff_m",
                    "motor_tau_s", "body_radius_m", "gravity_m_s2"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                fail(key, v, "must be finite and > 0")
        if len(self.inertia_kg_m2) != 3 or not all(math.isfinite(x) and x > 0 for x in self.inertia_kg_m2):
            fail("inertia_kg_m2", list(self.inertia_kg_m2), "need three finite values > 0")
        if len(self.drag_n_s_m) != 3 or not all(math.isfinite(x) and x >= 0 for x in self.drag_n_s_m):
            fail("drag_n_s_m", list(self.drag_n_s_m), "need three finite values >= 0")
        if not (math.isfinite(self.rotor_thrust_min_n) and 0 <= self.rotor_thrust_min_n
                < self.rotor_thrust_max_n):
            fail("rotor_thrust_min_n", self.rotor_thrust_min_n, "must be in [0, rotor_thrust_max_n)")
        if 4 * self.rotor_thrust_max_n <= self.mass_kg * self.gravity_m_s2:
            fail("rotor_thrust_max_n", self.rotor_thrust_max_n, "four rotors must lift more than the weight")
        if not (0 < self.max_tilt_rad < math.pi / 2):
            fail("max_tilt_rad", self.max_tilt_rad, "must be in (0, pi/2)")

    # ------------------------------------------------------------------ derived

    @property
    def weight_n(self) -> float:
        """M g, N."""
        return self.mass_kg * self.gravity_m_s2

    @property
    def thrust_max_n(self) -> float:
        """Largest total thrust, N."""
        return 4 * self.rotor_thrust_max_n

    def rotor_positions_flu(self) -> NDArray[np.float64]:
        """Rotor centres in the body frame, (4, 3) m: at 45°, 135°, 225°, 315° from body x."""
        ang = np.deg2rad([45.0, 135.0, 225.0, 315.0])
        return self.arm_length_m * np.stack([np.cos(ang), np.sin(ang), np.zeros(4)], axis=-1)

    def rotor_spin(self) -> NDArray[np.float64]:
        """Sign of each rotor's reaction torque about body z (+1: pushes the body counter-clockwise)."""
        return np.array([1.0, -1.0, 1.0, -1.0])

    def allocation(self) -> NDArray[np.float64]:
        """Map A (4, 4) from rotor thrusts (N) to (f N, M_x, M_y, M_z N m) in FLU: ``w = A @ T``.

        A rotor at r = (x, y, 0) pushing along +z gives the moment r × (0, 0, T) = (y T, -x T, 0);
        its drag torque is ``spin * moment_coeff_m * T`` about z.
        """
        r = self.rotor_positions_flu()
        return np.stack([np.ones(4), r[:, 1], -r[:, 0], self.rotor_spin() * self.moment_coeff_m])


class _GainsFile(msgspec.Struct, forbid_unknown_fields=True):
    k_x: Vec3 = Gains.k_x
    k_v: Vec3 = Gains.k_v
    k_R: Vec3 = Gains.k_R  # noqa: N815
    k_Omega: Vec3 = Gains.k_Omega  # noqa: N815


class _AirframeFile(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    mass_kg: float
    inertia_kg_m2: Vec3
    arm_length_m: float
    rotor_thrust_max_n: float
    moment_coeff_m: float
    motor_tau_s: float
    rotor_thrust_min_n: float = 0.0
    drag_n_s_m: Vec3 = (0.0, 0.0, 0.0)
    max_tilt_rad: float = math.pi / 4
    body_radius_m: float = 0.35
    gravity_m_s2: float = 9.80665
    gains: _GainsFile = msgspec.field(default_factory=_GainsFile)


def parse_airframe(text: str | bytes, where: str = "<airframe>") -> Airframe:
    """Parse and validate airframe TOML; ``where`` names the source in error messages."""
    try:
        raw = msgspec.toml.decode(text, type=_AirframeFile)
    except msgspec.ValidationError as exc:
        raise AirframeError(f"{where}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise AirframeError(f"{where}: not valid TOML: {exc}") from None
    try:
        gains = Gains(**msgspec.structs.asdict(raw.gains))
        kw = msgspec.structs.asdict(raw)
        kw["gains"] = gains
        return Airframe(**kw)
    except AirframeError as exc:
        raise AirframeError(f"{where}: {exc}") from None


def builtin_airframes() -> list[str]:
    """Names of the airframes shipped with radswarm (``firefly``, ...)."""
    root = resources.files("sitl_sim") / "airframes"
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))


def load_airframe(name_or_path: str | Path = "firefly") -> Airframe:
    """Load a built-in airframe by name, or an airframe file by path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        try:
            text = p.read_bytes()
        except OSError as exc:
            raise AirframeError(f"airframe file {str(p)!r} cannot be read: {exc.strerror}") from None
        return parse_airframe(text, str(p))
    res = resources.files("sitl_sim") / "airframes" / f"{name_or_path}.toml"
    if not res.is_file():
        raise AirframeError(
            f"unknown airframe {str(name_or_path)!r}: not a file, and not one of "
            f"{', '.join(builtin_airframes())}"
        )
    return parse_airframe(res.read_bytes(), f"airframe {str(name_or_path)!r}")

"""radswarm SITL: simulated vehicles behind PX4-compatible MAVLink endpoints, target and detectors.

It holds the quadrotor dynamics (eq. 9), the geometric controller (eq. 10), a PX4-compatible
autopilot behind a MAVLink endpoint per vehicle, the moving target and the detectors (eq. 1).
"""

from __future__ import annotations

__all__ = ["warm_up"]


def warm_up() -> None:
    """Compile every numba kernel of the SITL now, or load it from the cache beside its source.

    The kernels (``sitl_sim.kernels``) compile on first use; on a clean checkout that costs the
    first process several seconds, which a test suite or service would rather pay up front than
    inside its first time-limited step. Runs each public kernel once on one vehicle in the paper
    world; safe to call more than once (later calls take milliseconds).
    """
    # imported here: `import sitl_sim` (the CLI's --help, the autopilot alone) stays free of numba
    import numpy as np

    from protocol.world import load_scenario
    from sitl_sim.controller import GeometricController, Reference
    from sitl_sim.dynamics import QuadDynamics, make_state
    from sitl_sim.lockstep import LockstepSim, ObstacleField, SimConfig

    world = load_scenario("paper")
    sim = LockstepSim(SimConfig(n_vehicles=1, scenario=world))    # advance, update_setpoints
    ObstacleField(world.obstacles).distances(sim.pos_enu)
    dyn = QuadDynamics(sim.cfg.airframe)
    X = make_state(sim.pos_enu)
    z3, z1 = np.zeros((1, 3)), np.zeros(1)
    out = GeometricController(sim.cfg.airframe)(
        X[:, 0:3], z3, z3, np.eye(3)[None], z3, Reference(X[:, 0:3], z3, z3, z3, z3, z1, z1, z1))
    cmd = dyn.mix(out.thrust_n, out.moment_flu)
    dyn.derivative(X, cmd)
    dyn.step(X, cmd, 0.002)

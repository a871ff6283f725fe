"""radswarm SITL: quadrotor dynamics (eq. 9), geometric controller (eq. 10), a PX4-compatible
autopilot behind a MAVLink endpoint per vehicle, the moving target and the detectors (eq. 1)."""

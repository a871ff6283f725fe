"""radswarm ground station: formation (eq. 4), assignment (eq. 5), navigation (eqs. 6-8),
detection (eqs. 1-3), the fleet link manager and the ``gcs`` command line."""

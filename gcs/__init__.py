"""radswarm ground station: the algorithms, the fleet link manager and the ``gcs`` command line.

The algorithms are formation (eq. 4), assignment (eq. 5), navigation (eqs. 6-8) and
detection (eqs. 1-3).
"""

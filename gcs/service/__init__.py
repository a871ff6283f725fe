"""The ground station's I/O edge: everything around ``gcs.core`` that touches the world.

The fleet's MAVLink links (``links``), the serve loop (``loop``, ``serve``), bring-up and
landing (``bringup``), the formation QP solved beside the loop (``formation_worker``), the run
recorder (``recorder``) and the one-machine demo (``demo``).
"""

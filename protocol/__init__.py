"""The wire contract between radswarm's processes.

It holds the MAVLink helpers (``protocol.mavlink``), frame conversion (``protocol.frames``),
the Zenoh key space and payloads (``protocol.topics``) and the scenario file
(``protocol.world``). It imports neither ``gcs`` nor ``sitl_sim``.
"""

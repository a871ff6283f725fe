"""Tools that run beside radswarm's processes but are no part of them.

``radswarm_tools.impair`` is a userspace fault-injection relay for UDP and TCP links (loss,
delay, jitter, duplication, reordering, corruption and outages, scripted over time): the
network emulation the project's tests and users run where ``tc netem`` is not available.
Nothing here imports ``gcs`` or ``sitl_sim`` (an import-linter contract in pyproject.toml);
the tools talk to them over their sockets only.
"""

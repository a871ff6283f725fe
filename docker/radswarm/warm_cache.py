"""Image build step: compile every numba kernel of the image into NUMBA_CACHE_DIR.

sitl-sim's physics and controller and gcs serve's planner are numba kernels that
compile on first use (several seconds each on a clean install). Compiled here,
once, every container of the image loads them from the cache instead. Exits
non-zero, failing the build, if anything does not compile.
"""

from __future__ import annotations

from gcs.core.planner import FleetPlanner
from protocol.world import load_scenario
from sitl_sim import warm_up


def main() -> None:
    warm_up()
    FleetPlanner(load_scenario("paper"))   # compiles or loads the planner's kernels at construction


if __name__ == "__main__":
    main()

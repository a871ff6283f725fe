"""Image build step: fill NUMBA_CACHE_DIR with sitl-sim's compiled kernels.

sitl-sim compiles (or loads from the cache) its numba kernels before it opens
its links and prints its start line, so one start, read up to that line, and a
clean stop leave a cache that every container of the image loads instead of
compiling again at each start (about 10 s of CPU per vehicle). Exits non-zero,
failing the build, if sitl-sim does not start and stop cleanly. Arguments are
passed on to sitl-sim (the tests give it free ports).
"""

from __future__ import annotations

import signal
import subprocess
import sys


def main() -> int:
    proc = subprocess.Popen(["sitl-sim", "--vehicles", "1", "--zenoh", "none", *sys.argv[1:]],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(60)
    if not line.startswith("sitl-sim:") or code != 0:
        print(f"sitl-sim did not start and stop cleanly (exit {code}): {line!r}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

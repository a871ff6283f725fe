"""The command line of the relay: ``python -m radswarm_tools.impair`` (or ``radswarm-impair``).

Bad input (a malformed link, a value out of range, a broken scenario file) prints one line,
``error: ...``, and exits with code 2, before any socket opens; a socket that cannot be bound
exits with code 1. See the package docstring for the whole guide.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import re
import sys
from collections.abc import Callable, Sequence
from typing import Literal, NoReturn

from radswarm_tools.impair.core import LIMITS, Impairment
from radswarm_tools.impair.relay import LinkSpec, RelayError, serve
from radswarm_tools.impair.scenario import ScenarioError, Schedule, load_scenario

__all__ = ["build_parser", "main"]

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")

# flag -> Impairment key, for the base impairment every link gets
_FLAGS = {"--loss": "loss", "--delay": "delay_s", "--jitter": "jitter_s", "--duplicate": "duplicate",
          "--reorder": "reorder", "--reorder-gap": "reorder_s", "--corrupt": "corrupt"}
_FLAG_HELP = {
    "loss": "probability a datagram is dropped (TCP: retransmitted, +0.2 s)",
    "delay_s": "added one-way delay, s",
    "jitter_s": "uniform jitter of the delay, +/- s (clipped at zero delay)",
    "duplicate": "probability a datagram is sent twice (UDP only)",
    "reorder": "probability a datagram is held back by --reorder-gap (UDP only)",
    "reorder_s": "how long a reordered datagram is held back, s (default 0.02)",
    "corrupt": "probability one bit of a datagram or TCP chunk is flipped",
}

_DESCRIPTION = """\
A fault-injection relay for UDP and TCP links: loss, delay, jitter, duplication,
reordering, corruption and outages, per link and direction, seeded, scripted over
time by a scenario file. Side A of a link is where the relay listens, side B where
it forwards to; direction a_to_b is A -> B, b_to_a the replies.
"""

_EPILOG = """\
links:
  --udp NAME=LISTEN_HOST:PORT,TARGET_HOST:PORT   datagrams from A go to B; B's go back
                                                 to the last address that sent to A
  --tcp NAME=LISTEN_HOST:PORT,TARGET_HOST:PORT   each connection accepted on A gets its
                                                 own connection to B
  A listen port of 0 takes a free one; the "ready" line says which.

scenario file (TOML), times in s since the relay started, later phases win:
  [[phase]]
  link = "mav2"          # omitted: every link
  direction = "both"     # or "a_to_b", "b_to_a"
  from_s = 20            # default 0
  to_s = 30              # default: for ever
  loss = 0.2             # also delay_s, jitter_s, duplicate, reorder, reorder_s,
                         # corrupt, down = true

output: JSON lines on stdout: "ready" once bound (with t0_monotonic, the scenario's
t = 0 on the machine's monotonic clock), "stats" every --stats s and a final one on
SIGINT/SIGTERM (per link and direction: packets/bytes in and out, dropped,
duplicated, corrupted, reordered, retransmitted, delayed, errors).

example: sitl-sim vehicle 2 sends its offboard link to 14541, gcs serve listens on
udpin:127.0.0.1:24541, sitl-sim and gcs serve connect to Zenoh at tcp/127.0.0.1:7448:
  python -m radswarm_tools.impair --udp mav2=127.0.0.1:14541,127.0.0.1:24541 \\
      --tcp zenoh=127.0.0.1:7448,127.0.0.1:7447 --scenario configs/impair-example.toml

full guide: python -m pydoc radswarm_tools.impair
"""


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line: ``error: ...``, exit code 2."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"error: {message}\n")
        raise SystemExit(2)


def _address(text: str, *, min_port: int) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: an address is HOST:PORT")
    if not min_port <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: port must be in {min_port}..65535")
    return host.removeprefix("[").removesuffix("]"), int(port)  # [::1]:14540 -> ::1


def _link(kind: Literal["udp", "tcp"]) -> Callable[[str], LinkSpec]:
    def parse(text: str) -> LinkSpec:
        name, sep, rest = text.partition("=")
        listen, sep2, target = rest.partition(",")
        if not sep or not sep2:
            raise argparse.ArgumentTypeError(f"{text!r}: a link is NAME=LISTEN_HOST:PORT,TARGET_HOST:PORT")
        if not _NAME_RE.match(name):
            raise argparse.ArgumentTypeError(f"{name!r}: a link name is letters, digits, '_', '.', '-'")
        return LinkSpec(name, kind, _address(listen, min_port=0), _address(target, min_port=1))

    return parse


def _bounded(key: str) -> Callable[[str], float]:
    lo, hi = LIMITS[key]

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not lo <= value <= hi:  # NaN fails too
            raise argparse.ArgumentTypeError(f"{text!r}: must be a number in [{lo:g}, {hi:g}]")
        return value

    return parse


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a number of seconds > 0")
    return value


def _seed(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: must be an integer >= 0")
    return int(text)


def build_parser() -> argparse.ArgumentParser:
    """The relay's argument parser."""
    p = _Parser(prog="python -m radswarm_tools.impair", description=_DESCRIPTION, epilog=_EPILOG,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    links = p.add_argument_group("links (at least one; repeatable)")
    links.add_argument("--udp", action="append", default=[], type=_link("udp"),
                       metavar="NAME=LISTEN_HOST:PORT,TARGET_HOST:PORT", help="a UDP link")
    links.add_argument("--tcp", action="append", default=[], type=_link("tcp"),
                       metavar="NAME=LISTEN_HOST:PORT,TARGET_HOST:PORT", help="a TCP link")
    base = p.add_argument_group("impairment of every link, both directions, throughout "
                                "(the scenario's phases override it)")
    for flag, key in _FLAGS.items():
        lo, hi = LIMITS[key]
        metavar = "P" if hi == 1.0 else "S"
        base.add_argument(flag, dest=key, type=_bounded(key), metavar=metavar,
                          help=f"{_FLAG_HELP[key]}; in [{lo:g}, {hi:g}]")
    p.add_argument("--scenario", metavar="FILE", help="TOML file of [[phase]] tables (see below)")
    p.add_argument("--seed", type=_seed, default=0, metavar="N",
                   help="seed of every link direction's random stream (default 0)")
    p.add_argument("--tcp-outage", choices=("stall", "close"), default="stall",
                   help="a TCP link that is down holds its data until it is up again (stall, default) "
                        "or closes its connections and refuses new ones while down (close)")
    p.add_argument("--stats", type=_positive, metavar="S",
                   help="print the counters every S seconds (always: once at exit)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the relay from the command line; the process's exit code.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 after SIGINT or SIGTERM, 1 when a socket cannot be opened; bad input exits with 2.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    links: list[LinkSpec] = [*args.udp, *args.tcp]
    if not links:
        parser.error("give at least one link: --udp NAME=... or --tcp NAME=...")
    names = [s.name for s in links]
    if dup := sorted({n for n in names if names.count(n) > 1}):
        parser.error(f"link name given twice: {', '.join(dup)}")
    base = Impairment(**{k: v for k in _FLAGS.values() if (v := getattr(args, k)) is not None})
    try:
        phases = load_scenario(args.scenario, links=names) if args.scenario else ()
    except ScenarioError as exc:
        parser.error(str(exc))
    logging.basicConfig(level=logging.WARNING, format="impair: %(message)s", stream=sys.stderr)
    try:
        asyncio.run(serve(links, Schedule(base, phases), seed=args.seed, tcp_outage=args.tcp_outage,
                          stats_every=args.stats, out=sys.stdout))
    except RelayError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 1
    return 0

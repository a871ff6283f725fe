"""The ``sitl-sim`` command line: N PX4-compatible simulated quadrotors, the target and detectors.

    sitl-sim --vehicles 3                    # sysids 1..3, offboard links to 14540..14542, GCS to 14550
    sitl-sim --vehicles 1 --sysid 4          # one vehicle alone (one per host or container)
    sitl-sim --vehicles 50 --sysid 51        # sysids 51..100: one shard of a fleet spread over processes
    sitl-sim --clock-offset 5                # vehicles whose clocks run 5 s ahead of the host's

Bad arguments print a message naming the option and exit with status 2;
SIGINT and SIGTERM stop the fleet cleanly (links and the Zenoh session closed)
well within 2 s.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Annotated

import typer

__all__ = ["app", "main"]

app = typer.Typer(
    name="sitl-sim",
    help="radswarm SITL: N PX4-compatible simulated quadrotors, a moving target and detectors.",
    add_completion=False,
)

_NO_ZENOH = ("none", "off")
# Heavy imports (pymavlink, zenoh, numpy) wait until the options parse, so a mistyped
# command line fails fast; the default router itself comes from protocol.topics.
_ROUTER_HELP = "Zenoh endpoint to connect to (repeatable; 'none': off); default tcp/127.0.0.1:7447"
# sitl_sim.node.MAX_CLOCK_OFFSET_S, without importing the node before the options parse.
_MAX_CLOCK_OFFSET_S = 1e6


def _fail(option: str, message: str) -> typer.BadParameter:
    return typer.BadParameter(message, param_hint=option)


@app.command()
def run(
    vehicles: Annotated[int, typer.Option("--vehicles", "-n", min=1, max=254,
                                          help="number of vehicles in this process")] = 1,
    sysid: Annotated[int | None, typer.Option(
        "--sysid", min=1, max=254,
        help="sysid of the first vehicle (the others follow); a fleet's shards each take their range. "
             "Default 1")] = None,
    base_port: Annotated[int, typer.Option(
        "--base-port", min=1, max=65535, help="sysid K sends its offboard link to this port + K - 1")
    ] = 14540,
    gcs_port: Annotated[int, typer.Option("--gcs-port", min=1, max=65535,
                                          help="every vehicle sends its GCS link to this port")] = 14550,
    host: Annotated[str, typer.Option("--host", help="host the links send to")] = "127.0.0.1",
    scenario: Annotated[str, typer.Option("--scenario", help="built-in scenario name or TOML file")
                        ] = "paper",
    signing_key: Annotated[Path | None, typer.Option(
        "--signing-key", help="MAVLink 2 signing key file (32 raw bytes or 64 hex); enforces signing")
    ] = None,
    fleet: Annotated[str, typer.Option("--fleet", help="fleet name in the Zenoh keys")] = "default",
    cold: Annotated[bool, typer.Option("--cold", help="no radiation source: detectors count background only")
                    ] = False,
    source_a: Annotated[float, typer.Option(
        "--source-intensity", help="source intensity a of eq. (1) (1.7e4 ~ 5 uCi Cf-252)")] = 1.7e4,
    background_cps: Annotated[float, typer.Option(
        "--background", help="detector background rate beta, counts/s")] = 0.00583,
    cross_section_m2: Annotated[float, typer.Option(
        "--cross-section", help="detector cross-section chi, m^2")] = 2.77e-6,
    seed: Annotated[int, typer.Option("--seed", min=0, help="seed of every random number generator")] = 0,
    zenoh: Annotated[list[str] | None, typer.Option(
        "--zenoh", help=_ROUTER_HELP)
    ] = None,
    zenoh_certs: Annotated[Path | None, typer.Option(
        "--zenoh-certs", help="directory of fleet credentials (gcs certs): ca.pem and vehicle-<sysid> / "
        "tracker certificates and keys; connects over mutual TLS (tls/ endpoints)")] = None,
    target_epoch: Annotated[float | None, typer.Option(
        "--target-epoch", min=0, help="Unix time (s) the target started its path; give every process of "
        "one fleet the same value so they share the target (default: now)")] = None,
    clock_offset: Annotated[float, typer.Option(
        "--clock-offset", help="s: every vehicle's clock runs this far ahead of the host's (negative: "
        "behind), in its count batches and SYSTEM_TIME; the target track stays on the host's clock")] = 0.0,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="log every event")] = False,
) -> None:
    """Run the simulated fleet in real time until SIGINT or SIGTERM."""
    if not (math.isfinite(clock_offset) and abs(clock_offset) <= _MAX_CLOCK_OFFSET_S):
        raise _fail("--clock-offset", f"{clock_offset:g} s: must be finite and at most "
                    f"{_MAX_CLOCK_OFFSET_S:g} s either way")
    from protocol.mavlink import SigningKey, SigningKeyError, load_signing_key
    from protocol.topics import DEFAULT_ROUTER, FleetKeys
    from protocol.world import ScenarioError, load_scenario
    from sitl_sim.node import NodeConfig, SitlNode

    first = 1 if sysid is None else sysid
    if first + vehicles - 1 > 254:
        raise _fail("--sysid", f"sysids {first}..{first + vehicles - 1} exceed 254")
    if target_epoch is not None and target_epoch > time.time() + 1.0:
        raise _fail("--target-epoch", f"{target_epoch} is in the future; give the time the target started")
    if base_port + first - 1 + vehicles - 1 > 65535:
        raise _fail("--base-port", f"offboard ports {base_port + first - 1}.. exceed 65535")
    try:
        FleetKeys(fleet)
    except ValueError as exc:
        raise _fail("--fleet", str(exc)) from None
    try:
        scn = load_scenario(scenario)
    except ScenarioError as exc:
        raise _fail("--scenario", str(exc)) from None
    key: SigningKey | None = None
    if signing_key is not None:
        try:
            key = load_signing_key(signing_key)
        except SigningKeyError as exc:
            raise _fail("--signing-key", str(exc)) from None
    endpoints = tuple(zenoh) if zenoh else (DEFAULT_ROUTER,)
    if any(e.lower() in _NO_ZENOH for e in endpoints):
        endpoints = ()
    if zenoh_certs is not None:
        from protocol.credentials import CertError, check_node_credentials, node_files

        for node in ("tracker", *(f"vehicle-{s}" for s in range(first, first + vehicles))):
            try:
                check_node_credentials(node_files(zenoh_certs, node))
            except CertError as exc:
                raise _fail("--zenoh-certs", str(exc)) from None
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from sitl_sim.detectors import DetectorModel

    try:
        detector = DetectorModel(chi_m2=cross_section_m2, beta_cps=background_cps, a=source_a)
    except ValueError as exc:
        raise _fail("--source-intensity/--background/--cross-section", str(exc)) from None
    try:
        cfg = NodeConfig(n_vehicles=vehicles, scenario=scn, first_sysid=first, host=host, base_port=base_port,
                         gcs_port=gcs_port, signing_key=key, fleet=fleet, hot=not cold, seed=seed,
                         zenoh_connect=endpoints, zenoh_credentials=zenoh_certs, target_epoch=target_epoch,
                         detector=detector, clock_offset_s=clock_offset)
    except ValueError as exc:
        raise _fail("options", str(exc)) from None

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        node = SitlNode(cfg)
        with node:
            last = first + vehicles - 1
            typer.echo(
                f"sitl-sim: {vehicles} vehicle(s), sysid {first}..{last}, offboard -> {host}:"
                f"{cfg.offboard_port(0)}..{cfg.offboard_port(vehicles - 1)}, gcs -> {host}:{gcs_port}, "
                f"scenario {scn.name!r}, fleet {fleet!r}, signing {'on' if key else 'off'}, "
                f"zenoh {', '.join(endpoints) or 'off'}{' (mutual TLS)' if zenoh_certs else ''}", err=False)
            sys.stdout.flush()
            stats = node.run(stop.is_set)
    except (OSError, ValueError) as exc:
        typer.echo(f"sitl-sim: {exc}", err=True)
        raise typer.Exit(1) from None
    out = logging.getLogger("sitl_sim")
    out.info("stopped: %d steps, max lag %.3f s, %d overruns (%.3f s dropped), %d messages received, "
             "%d contacts, %d throttled link reads", stats.steps, stats.max_lag_s, stats.overruns,
             stats.dropped_sim_s, stats.received, stats.contacts, stats.throttled)
    for link in stats.link_report():
        out.info("link-stats %s", json.dumps(link))


def main() -> None:
    """Run the ``sitl-sim`` command line."""
    app()

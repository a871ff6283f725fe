r"""A fault-injection relay for UDP and TCP links: network emulation in userspace.

``tc netem`` needs a kernel module that these machines do not have; network namespaces work,
but only move packets. This relay sits between two endpoints on the same machine (or two
namespaces) and does to their traffic what netem would: loss, delay, jitter, duplication,
reordering, corruption and outages, per link and per direction, seeded, and scripted over
time by a scenario file ("20 % loss from t = 20 s to 30 s, link 2 down at t = 40 s").

Running it
----------
``python -m radswarm_tools.impair`` (installed as ``radswarm-impair``)::

    python -m radswarm_tools.impair \
        --udp NAME=LISTEN_HOST:PORT,TARGET_HOST:PORT ...   # repeatable
        --tcp NAME=LISTEN_HOST:PORT,TARGET_HOST:PORT ...   # repeatable
        [--loss P] [--delay S] [--jitter S] [--duplicate P] [--reorder P]
        [--reorder-gap S] [--corrupt P]                    # every link, both directions
        [--scenario FILE] [--seed N] [--tcp-outage stall|close] [--stats S]

Side A of a link is where the relay listens, side B where it forwards to; ``a_to_b`` is the
direction A -> B, ``b_to_a`` the replies. Probabilities are in [0, 1], times in seconds. The
relay runs until SIGINT or SIGTERM; bad input prints one ``error: ...`` line, exit code 2.

UDP: datagrams from A go to B from a socket of the relay's; datagrams from B go back to the
last address that sent to A (one client per link). TCP: every connection accepted on A gets
its own connection to B; each direction's chunks are impaired and written in order.

What each impairment does
-------------------------
=========== =============================================== ==================================
key         UDP datagram                                    TCP chunk
=========== =============================================== ==================================
loss        dropped                                         retransmitted: +0.2 s (one RTO),
                                                            later chunks wait behind it
delay_s     sent that much later                            same, order kept
jitter_s    delay + uniform(-jitter, +jitter), >= 0;        same, order kept
            close datagrams can swap
duplicate   sent twice, the same bytes, at the same time    not applied
reorder     held back a further ``reorder_s`` (default      not applied
            0.02 s): datagrams within it overtake
corrupt     one bit flipped, the length kept                one bit flipped
down        dropped                                         ``--tcp-outage stall``: held until
                                                            the link is up, then sent in order;
                                                            ``close``: connections closed at
                                                            the outage's start, new ones
                                                            closed at once while it lasts
=========== =============================================== ==================================

An impairment is decided when a packet enters the relay (as netem does on enqueue): a
datagram that arrived just before an outage is still delivered. Every packet draws six
uniforms from its link direction's own stream (``numpy`` ``Generator`` seeded by ``--seed``,
the link's name and the direction), so the same seed and the same traffic give the same drop
pattern, whatever the other links or settings.

Scenario files
--------------
TOML, a list of ``[[phase]]`` tables; each applies to one ``link`` (omitted: every link) in
one ``direction`` (``"a_to_b"``, ``"b_to_a"``, ``"both"``: the default) from ``from_s``
(default 0) until ``to_s`` (default: for ever), seconds since the relay started, and sets any
of ``loss``, ``delay_s``, ``jitter_s``, ``duplicate``, ``reorder``, ``reorder_s``,
``corrupt``, ``down``. At each instant a link direction starts from the command line's base
impairment and every phase in force overrides the keys it sets, in file order (a later phase
wins). ``configs/impair-example.toml`` is a commented example. A broken file is refused before
any socket opens, naming the key: ``error: FILE: phase[1].loss = 1.5: must be float <= 1.0``.

Output
------
JSON lines on stdout. ``{"event": "ready", "t0_monotonic": ..., "links": {...}}`` once every
socket is bound, with the addresses bound (a listen port of 0 takes a free one) and the
scenario's t = 0 on the machine's monotonic clock (``time.monotonic()`` in another process).
``{"event": "stats", "final": false, "t_s": ..., "links": {NAME: {"kind": ..., "a_to_b":
{...}, "b_to_a": {...}}}}`` every ``--stats`` seconds and once with ``"final": true`` at exit.
Counters per direction: ``packets_in``, ``bytes_in``, ``packets_out``, ``bytes_out``
(duplicates included), ``dropped``, ``duplicated``, ``corrupted``, ``reordered``,
``retransmitted``, ``delayed`` and ``errors`` (a full socket buffer, ICMP port unreachable,
a failed connection to B); TCP links add ``connections`` (accepted) and ``open``.

Flying gcs serve and sitl-sim through it
----------------------------------------
sitl-sim vehicle i sends its offboard link to ``--host``:``--base-port`` + i and answers
whoever sends to it; ``gcs serve`` listens (``udpin``) where the deployment file says. Put the
relay where sitl-sim sends and point it at where gcs serve listens, e.g. with the vehicles'
endpoints in the deployment file moved to ``udpin:127.0.0.1:24540`` ... ``24542``::

    python -m radswarm_tools.impair \
        --udp mav1=127.0.0.1:14540,127.0.0.1:24540 \
        --udp mav2=127.0.0.1:14541,127.0.0.1:24541 \
        --udp mav3=127.0.0.1:14542,127.0.0.1:24542 \
        --tcp zenoh=127.0.0.1:7448,127.0.0.1:7447 \
        --scenario configs/impair-example.toml --stats 5
    sitl-sim --vehicles 3 --zenoh tcp/127.0.0.1:7448       # telemetry: a_to_b
    gcs serve ...                                          # setpoints: b_to_a

Zenoh clients (sitl-sim, gcs serve with ``[zenoh] endpoints = ["tcp/127.0.0.1:7448"]``)
connect to the relay's TCP link, which connects each of them to the router at 7447
(``a_to_b``: client to router). Start the relay first: the scenario's clock starts with it.

Modules
-------
``core`` (pure: ``Impairment``, ``Timeline``, ``plan_datagram``, ``plan_chunk``, ``Impairer``),
``scenario`` (``Phase``, ``Schedule``, ``load_scenario``), ``relay`` (the asyncio I/O edge,
``serve``), ``cli`` (``main``).
"""

from radswarm_tools.impair.cli import main

__all__ = ["main"]

"""Who may publish what: the Zenoh router's access control for one fleet, made from its team.

The router authenticates every TLS client by its certificate (mutual TLS, ``protocol.credentials``) and
grants each common name its keys of the fleet (docs/architecture.md, "Zenoh key space"):

=================  ===========================================================  ===========
subject            may publish                                                  subscribes
=================  ===========================================================  ===========
``vehicle-K``      ``vehicle/K/**`` (its counts), token ``alive/vehicle-K``     ``**``
``tracker``        ``target/track``, token ``alive/tracker``                    ``**``
``gcs``            ``formation``, ``detection``, ``vehicle/*/state``,           ``**``
                   token ``alive/gcs``
``viewer-*``       nothing                                                      ``**``
plain interfaces   nothing (a read-only listener for dashboards, if given)      ``**``
=================  ===========================================================  ===========

Everything else is denied (``default_permission = "deny"``), so a put from anyone else is
dropped at the router and reaches no other session. The ACL is a function of the fleet name
and the team's sysids only, so it cannot drift from the deployment it is made from
(``gcs router-config``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from protocol.topics import FleetKeys

__all__ = ["access_control", "router_config"]

# What every node of the fleet needs: declare its (liveliness) subscribers and queries, be sent
# what the others publish, and learn who subscribes: a publisher that hears of no subscriber
# never sends (Zenoh filters puts at the writer), so without that egress nothing flows.
_READ_INGRESS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_READ_EGRESS = ["put", "delete", "liveliness_token", "reply", "declare_subscriber"]


def _rule(rule_id: str, messages: list[str], flows: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys}


def access_control(fleet: str, sysids: Sequence[int], *, viewers: Sequence[str] = (),
                   plain_interfaces: Sequence[str] = ()) -> dict[str, Any]:
    """The ``access_control`` section of the router's configuration for ``fleet``'s team.

    Parameters
    ----------
    fleet : str
        The fleet name (a key chunk of ``radswarm/<fleet>/...``).
    sysids : sequence of int
        The team's MAVLink system ids; each gets a ``vehicle-<sysid>`` subject.
    viewers : sequence of str
        Names ``viewer-<name>`` allowed to read; ``viewer-*`` certificates are read-only anyway,
        this lists which common names are known.
    plain_interfaces : sequence of str
        Network interfaces (e.g. ``lo``) whose unauthenticated ``tcp/`` clients may read
        everything and publish nothing.
    """
    keys = FleetKeys(fleet)
    p = keys.prefix
    everything = keys.everything
    rules = [
        _rule("read-ingress", _READ_INGRESS, ["ingress"], [everything]),
        _rule("read-egress", _READ_EGRESS, ["egress"], [everything]),
        _rule("tracker-put", ["put"], ["ingress"], [keys.target_track]),
        _rule("tracker-alive", ["liveliness_token"], ["ingress"], [keys.alive("tracker")]),
        _rule("gcs-put", ["put"], ["ingress"], [keys.formation, keys.detection, keys.state("*")]),
        _rule("gcs-alive", ["liveliness_token"], ["ingress"], [keys.alive("gcs")]),
    ]
    subjects: list[dict[str, Any]] = [
        {"id": "tracker", "cert_common_names": ["tracker"]},
        {"id": "gcs", "cert_common_names": ["gcs"]},
    ]
    policies: list[dict[str, Any]] = [
        {"rules": ["read-ingress", "read-egress", "tracker-put", "tracker-alive"], "subjects": ["tracker"]},
        {"rules": ["read-ingress", "read-egress", "gcs-put", "gcs-alive"], "subjects": ["gcs"]},
    ]
    for sysid in sorted({int(s) for s in sysids}):
        node = f"vehicle-{sysid}"
        rules += [_rule(f"{node}-put", ["put"], ["ingress"], [f"{p}/vehicle/{sysid}/**"]),
                  _rule(f"{node}-alive", ["liveliness_token"], ["ingress"], [keys.alive(node)])]
        subjects.append({"id": node, "cert_common_names": [node]})
        policies.append({"rules": ["read-ingress", "read-egress", f"{node}-put", f"{node}-alive"],
                         "subjects": [node]})
    readers = [f"viewer-{v}" if not v.startswith("viewer-") else v for v in viewers]
    if readers:
        subjects.append({"id": "viewers", "cert_common_names": readers})
        policies.append({"rules": ["read-ingress", "read-egress"], "subjects": ["viewers"]})
    if plain_interfaces:
        subjects.append({"id": "plain", "interfaces": list(plain_interfaces)})
        policies.append({"rules": ["read-ingress", "read-egress"], "subjects": ["plain"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(fleet: str, sysids: Sequence[int], *, listen: Sequence[str], ca: str, cert: str, key: str,
                  viewers: Sequence[str] = (), plain_interfaces: Sequence[str] = ()) -> dict[str, Any]:
    """A whole Zenoh router configuration (``zenohd -c`` JSON5, or ``gcs demo``'s embedded router).

    Parameters
    ----------
    fleet, sysids, viewers, plain_interfaces
        As in ``access_control``.
    listen : sequence of str
        Endpoints to listen on: ``tls/HOST:PORT`` for the fleet, and a ``tcp/`` endpoint on a
        plain interface for read-only dashboards if wanted.
    ca, cert, key : str
        The fleet CA, and the router's own certificate and key (``gcs certs issue DIR router``).
    """
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": ca, "listen_certificate": cert, "listen_private_key": key,
            "enable_mtls": True, "verify_name_on_connect": True,
        }}},
        "access_control": access_control(fleet, sysids, viewers=viewers, plain_interfaces=plain_interfaces),
    }

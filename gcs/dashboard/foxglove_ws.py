"""The fleet live in Foxglove: its Zenoh traffic over the Foxglove WebSocket protocol.

``FoxgloveBridge`` runs foxglove-sdk's WebSocket server (subprotocol ``foxglove.sdk.v1``) and
one read-only Zenoh client session subscribed to ``radswarm/<fleet>/**`` and its liveliness
tokens. It serves the channels ``telemetry.mcap`` holds (``gcs.report.mcap``), built by the same
code (``gcs.report.foxglove_scene``), as the samples arrive:

- one JSON channel per Zenoh key (topic = the key), advertised at the key's first sample, with
  its struct's JSON schema; each message the sample's payload as published. A liveliness key
  carries ``{"alive": bool}``. A payload that does not decode as its key's struct (or, for a key
  of no known kind, is not JSON) and a deleted sample are left out, as in the file.
- ``/tf``, ``foxglove.FrameTransforms``: ``map`` to ``uav<sysid>`` at each ``vehicle/<sysid>/state``,
  ENU, rotated by the state's ``yaw_enu``.
- ``/scene``, ``foxglove.SceneUpdate``: a vehicle's marker at its first state, the target at each
  track, the formation goals at each ``formation``. A client that subscribes to ``/scene`` gets the
  whole scene at once (the scenario's obstacles, every vehicle, the last target and formation), so
  a Foxglove opened in mid-mission shows what one opened at the start does.

Every message's log time is its receive time (nanoseconds since the epoch, this machine's clock).

Read-only on both sides: the server offers no capability a client could publish, call or set
through, and the Zenoh session only subscribes. Samples are logged from Zenoh's callback threads
straight into the SDK, which queues at most ``backlog`` messages per client and drops a slow
client's oldest: a slow client never holds up the subscriber or the other clients.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import foxglove
import zenoh
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
from foxglove.messages import FrameTransforms, SceneEntity, SceneUpdate
from foxglove.websocket import ChannelView, Client, ServerListener, WebSocketServer

from gcs.report.foxglove_scene import (
    SCENE_TOPIC,
    TF_TOPIC,
    formation_entity,
    key_schema,
    obstacle_entities,
    stamp,
    target_entity,
    vehicle_entity,
    vehicle_transform,
)
from protocol.session import TlsFiles, open_session, session_config
from protocol.topics import DecodeError, FleetKeys, Formation, TargetTrack, VehicleState, decode, payload_kind
from protocol.world import Scenario

__all__ = ["BACKLOG", "DEFAULT_PORT", "SUBPROTOCOL", "FoxgloveBridge", "FoxgloveSettings"]

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765
"""Foxglove's usual WebSocket port."""
SUBPROTOCOL = "foxglove.sdk.v1"
"""The WebSocket subprotocol the server offers."""
BACKLOG = 1024
"""Messages the server queues per client before it drops that client's oldest."""


@dataclass(frozen=True)
class FoxgloveSettings:
    """What the Foxglove server serves and where it reads it.

    Attributes
    ----------
    fleet : str
        The fleet whose ``radswarm/<fleet>/**`` is served.
    connect : sequence of str
        Zenoh endpoints (the fleet router).
    tls : TlsFiles or None
        A viewer's credentials (``viewer-<name>``) for ``tls/`` endpoints.
    host, port : str, int
        The WebSocket address; port 0 picks a free one.
    scenario : Scenario or None
        The world flown, for the obstacles; none drawn without it.
    backlog : int
        Messages queued per client.
    """

    fleet: str
    connect: Sequence[str]
    tls: TlsFiles | None = None
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    scenario: Scenario | None = None
    backlog: int = BACKLOG


class _Listener(ServerListener):
    """Counts subscriptions and sends the whole scene to a client subscribing to ``/scene``.

    Every other request keeps the defaults.
    """

    def __init__(self, bridge: FoxgloveBridge) -> None:
        self._bridge = bridge

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._bridge._lock:
            self._bridge.subscriptions[channel.topic] += 1
        if channel.topic == SCENE_TOPIC:
            self._bridge.resend_scene()

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._bridge._lock:
            self._bridge.subscriptions[channel.topic] -= 1


class FoxgloveBridge:
    """The WebSocket server and its Zenoh session; ``start()``, then ``stop()``.

    Both calls block (a Zenoh session opens in them): call them from a thread of their own when
    on an event loop.
    """

    def __init__(self, settings: FoxgloveSettings) -> None:
        self.settings = settings
        self.keys = FleetKeys(settings.fleet)
        self.address: tuple[str, int] | None = None
        self.samples = 0
        self.skipped = 0
        self.subscriptions: Counter[str] = Counter()  # by topic, as the server holds them
        self._ctx = foxglove.Context()
        self._lock = threading.Lock()  # Zenoh calls back from several threads
        self._channels: dict[str, foxglove.Channel] = {}
        self._tf = FrameTransformsChannel(TF_TOPIC, context=self._ctx)
        self._scene = SceneUpdateChannel(SCENE_TOPIC, context=self._ctx)
        self._vehicles: dict[int, SceneEntity] = {}
        self._target: SceneEntity | None = None
        self._formation: SceneEntity | None = None
        self._server: WebSocketServer | None = None
        self._session_cm: Any = None
        self._declared: list[Any] = []

    # -- life cycle
    def start(self) -> tuple[str, int]:
        """Listen for WebSocket clients, then open the Zenoh session and subscribe; the bound address.

        Raises
        ------
        OSError
            The address cannot be bound (in use, or not this machine's).
        """
        s = self.settings
        try:
            self._server = foxglove.start_server(
                name=f"radswarm {s.fleet}", host=s.host, port=s.port, capabilities=[],
                server_listener=_Listener(self), context=self._ctx, message_backlog_size=s.backlog)
        except RuntimeError as exc:  # the SDK reports a failed bind as a RuntimeError
            raise OSError(str(exc).removeprefix("FoxgloveError: ")) from None
        self.address = (s.host, self._server.port)
        try:
            cfg = session_config("client", connect=s.connect, tls=s.tls)
            self._session_cm = open_session(cfg)
            session = self._session_cm.__enter__()
            self._declared.append(session.declare_subscriber(self.keys.everything, self.feed))
            self._declared.append(session.liveliness().declare_subscriber(
                self.keys.alive(), self.feed, history=True))
        except BaseException:
            self.stop()
            raise
        return self.address

    def stop(self) -> None:
        """Close the Zenoh session, then the server (its clients are disconnected)."""
        if self._session_cm is not None:
            cm, self._session_cm = self._session_cm, None
            cm.__exit__(None, None, None)
        if self._server is not None:
            server, self._server = self._server, None
            server.stop()

    # -- from Zenoh's threads
    def feed(self, sample: zenoh.Sample) -> None:
        """Log ``sample`` on its key's channel (and to ``/tf``, ``/scene`` by its kind); never raises."""
        try:
            self._feed(sample)
        except Exception:
            log.exception("foxglove: sample on %s dropped", getattr(sample, "key_expr", "?"))

    def _feed(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive_key = zenoh.KeyExpr(self.keys.alive()).intersects(sample.key_expr)
        deleted = sample.kind == zenoh.SampleKind.DELETE
        if deleted and not alive_key:
            return
        ns = time.time_ns()
        self.samples += 1
        if alive_key:
            self._channel(key, liveliness=True).log(json.dumps({"alive": not deleted}).encode(), log_time=ns)
            return
        payload = sample.payload.to_bytes()
        kind = payload_kind(key, self.settings.fleet)
        value: Any = decode(payload, kind) if kind is not None else None
        if isinstance(value, DecodeError) or (kind is None and not _is_json(payload)):
            self.skipped += 1
            return
        self._channel(key).log(payload, log_time=ns)
        if isinstance(value, VehicleState):
            self._tf.log(FrameTransforms(transforms=[vehicle_transform(
                value.sysid, value.pos_enu, stamp(ns), value.yaw_enu)]), log_time=ns)
            if value.sysid not in self._vehicles:
                with self._lock:
                    entity = self._vehicles.setdefault(value.sysid, vehicle_entity(value.sysid, stamp(ns)))
                self._scene.log(SceneUpdate(entities=[entity]), log_time=ns)
        elif isinstance(value, TargetTrack):
            self._target = target_entity(value.pos_enu, stamp(ns))
            self._scene.log(SceneUpdate(entities=[self._target]), log_time=ns)
        elif isinstance(value, Formation):
            self._formation = formation_entity(value.sysids, value.goals_enu, stamp(ns))
            self._scene.log(SceneUpdate(entities=[self._formation]), log_time=ns)

    def _channel(self, key: str, liveliness: bool = False) -> foxglove.Channel:
        ch = self._channels.get(key)
        if ch is None:
            with self._lock:
                ch = self._channels.get(key)
                if ch is None:
                    ch = self._channels[key] = foxglove.Channel(
                        key, schema=key_schema(key, self.settings.fleet, liveliness),
                        message_encoding="json", context=self._ctx)
        return ch

    # -- from the server's thread
    def resend_scene(self) -> None:
        """Log the whole scene: obstacles, every vehicle, the last target and formation."""
        ns = time.time_ns()
        with self._lock:
            entities = obstacle_entities(self.settings.scenario, stamp(ns)) + list(self._vehicles.values())
        entities += [e for e in (self._target, self._formation) if e is not None]
        self._scene.log(SceneUpdate(entities=entities), log_time=ns)


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _is_json(payload: bytes) -> bool:
    """Whether ``payload`` is strict JSON (no NaN or Infinity): a JSON channel carries nothing else."""
    try:
        json.loads(payload, parse_constant=_reject_constant)
    except (ValueError, RecursionError):
        return False
    return True

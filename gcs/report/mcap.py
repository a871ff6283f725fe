"""``telemetry.mcap``: a run directory as one MCAP file for Foxglove (or Lichtblick, rerun).

``write_mcap`` converts what a run directory holds into ``MCAP_FILE`` (with ``foxglove-sdk``):

- one JSON channel per Zenoh key of ``zenoh.jsonl`` (topic = the key, e.g.
  ``radswarm/<fleet>/vehicle/1/state``), each payload as recorded, log time the recorder's
  receive time ``t``; its JSON schema is ``msgspec.json.schema`` of the key's
  ``protocol.topics`` struct (schema name ``radswarm.<Struct>``, encoding ``jsonschema``; a
  key of no known kind gets an empty schema). Liveliness keys (``alive/<node>``) carry
  ``{"alive": bool}`` (``radswarm.Liveliness``). Malformed and deleted samples are left out.
- ``/tf``, ``foxglove.FrameTransforms``: frame ``map`` to ``uav<sysid>`` at every position
  of each vehicle's tlog, as ``gcs.report.load`` reconstructs them (LOCAL_POSITION_NED in
  ENU, on the receive clock); the rotation is the identity (the series holds no attitude).
- ``/scene``, ``foxglove.SceneUpdate``: at the first sample, the scenario's obstacles
  (``protocol.world`` Box, Cylinder, Sphere) in ``map`` and one marker per vehicle locked to
  its ``uav<sysid>`` frame; then the target at each track sample (``target``) and the
  formation goals at each ``formation`` sample (``formation``), each replacing the last.

Frames and time: ``map`` is the fleet frame, ENU (x east, y north, z up, metres), the frame
of every position in the run (Foxglove's 3D panel takes z up, so no conversion is made).
Every time is an integer of nanoseconds since the Unix epoch on the recording machine's
receive clock, as ``gcs.report.load``'s series are (log time = publish time = that).

The schemas, frames and entities come from ``gcs.report.foxglove_scene``, which the live
Foxglove WebSocket server (``gcs dashboard --foxglove``) uses too.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import foxglove
import msgspec
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
from foxglove.messages import FrameTransform, FrameTransforms, SceneUpdate

from gcs.report.foxglove_scene import (
    MAP_FRAME,
    SCENE_TOPIC,
    TF_TOPIC,
    formation_entity,
    key_schema,
    obstacle_entities,
    payload_schema,
    stamp,
    target_entity,
    vehicle_entity,
    vehicle_frame,
    vehicle_transform,
)
from gcs.report.load import RunData, _record_decoder, load_run
from gcs.rundir import ZENOH_LOG
from protocol.topics import DecodeError, Formation, decode, payload_kind
from protocol.world import Scenario

__all__ = ["MAP_FRAME", "MCAP_FILE", "SCENE_TOPIC", "TF_TOPIC", "payload_schema", "vehicle_frame",
           "write_mcap"]

MCAP_FILE = "telemetry.mcap"
"""File name of the MCAP inside a run directory."""


def _ns(t_s: float) -> int:
    return round(t_s * 1e9)


def _records(run: RunData) -> list[Any]:
    prefix = f"radswarm/{run.fleet}/"
    out = []
    for line in (run.directory / ZENOH_LOG).read_bytes().splitlines():
        try:
            r = _record_decoder.decode(line)
        except msgspec.DecodeError:
            continue  # load_run warned of it
        if r.key.startswith(prefix) and r.error is None and not r.deleted and (r.alive is not None
                                                                                or len(r.payload)):
            out.append(r)
    return out


def write_mcap(directory: str | Path, scenario: Scenario | None = None, *, run: RunData | None = None,
               fleet: str | None = None) -> Path:
    """Write ``telemetry.mcap`` of a run directory (module docstring: what it holds); return its path.

    Parameters
    ----------
    directory : str or Path
        The run directory (tlogs and ``zenoh.jsonl``).
    scenario : Scenario, optional
        The world flown, for the obstacles; none drawn without it.
    run : RunData, optional
        The directory already loaded by ``load_run`` (else it is loaded here, with ``fleet``).
    fleet : str, optional
        See ``load_run``.

    Raises
    ------
    RunDataError
        As ``load_run``. The file is written under a temporary name and renamed, so a failure
        leaves any earlier ``telemetry.mcap`` as it was.
    """
    d = Path(directory)
    if run is None:
        run = load_run(d, fleet)
    records = _records(run)
    events: list[tuple[int, int, Any, Any]] = []  # (log time ns, order, channel, message)

    def add(ns: int, channel: Any, msg: Any) -> None:
        events.append((ns, len(events), channel, msg))

    target = d / MCAP_FILE
    tmp = d / f".{MCAP_FILE}.tmp"
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx)
    try:
        channels: dict[str, foxglove.Channel] = {}
        for r in records:
            ch = channels.get(r.key)
            if ch is None:
                schema = key_schema(r.key, run.fleet or "", liveliness=r.alive is not None)
                ch = channels[r.key] = foxglove.Channel(r.key, schema=schema, message_encoding="json",
                                                        context=ctx)
            add(_ns(r.t), ch, json.dumps({"alive": r.alive}).encode() if r.alive is not None
                else bytes(r.payload))

        tf = FrameTransformsChannel(TF_TOPIC, context=ctx)
        by_time: dict[int, list[FrameTransform]] = {}
        for sysid in run.sysids:
            v = run.vehicles[sysid]
            for t, p in zip(v.t_s.tolist(), v.pos_enu_m.tolist(), strict=True):
                ns = _ns(t)
                by_time.setdefault(ns, []).append(vehicle_transform(sysid, p, stamp(ns)))
        for ns, transforms in by_time.items():
            add(ns, tf, FrameTransforms(transforms=transforms))

        scene = SceneUpdateChannel(SCENE_TOPIC, context=ctx)
        for t, p in zip(run.target.t_s.tolist(), run.target.pos_enu_m.tolist(), strict=True):
            ns = _ns(t)
            add(ns, scene, SceneUpdate(entities=[target_entity(p, stamp(ns))]))
        for r in records:
            if r.alive is None and payload_kind(r.key, run.fleet or "") is Formation:
                f = decode(r.payload, Formation)
                if isinstance(f, DecodeError):
                    continue
                ns = _ns(r.t)
                add(ns, scene, SceneUpdate(entities=[formation_entity(f.sysids, f.goals_enu, stamp(ns))]))

        first = min((e[0] for e in events), default=_ns(run.t0_s))
        world = obstacle_entities(scenario, stamp(first))
        world += [vehicle_entity(s, stamp(first)) for s in run.sysids if run.vehicles[s].t_s.size]
        events.append((first, -1, scene, SceneUpdate(entities=world)))  # before anything else at `first`

        events.sort(key=lambda e: (e[0], e[1]))
        for ns, _, ch, msg in events:
            ch.log(msg, log_time=ns)
        writer.close()
        os.replace(tmp, target)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    return target

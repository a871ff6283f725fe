"""A campaign directory: ``campaign.json`` (what the campaign is) and ``runs.jsonl`` (one row per run).

``campaign.json`` holds the campaign's identity, written when it starts: the hash of the
resolved configuration (``config_hash``: every value of the deployment file, the scenario's
content in place of its path) and the settings that change what a seed's row is (hot fraction,
draw spreads, time limit, take-off height). A later ``gcs campaign`` on the same directory must
have the same identity, or it is refused (``CampaignError``): its rows would not be comparable.
The number of runs and the first seed are not part of it: a campaign grows by asking for more.

``runs.jsonl`` is appended one line per finished run and flushed at once, so a killed campaign
keeps every finished row. Reading it back, a last line without its newline or that is not JSON
(the run being written when the process died) is left out with a warning and cut off the file,
so the next row starts on a line of its own; a broken line before the last is an error.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import msgspec

from gcs.campaign.draws import DrawParams
from gcs.config import DeploymentConfig

__all__ = ["CAMPAIGN_FILE", "RUNS_FILE", "CampaignError", "CampaignIdentity", "RunsFile", "check_campaign",
           "config_hash", "open_campaign", "read_rows"]

log = logging.getLogger(__name__)

CAMPAIGN_FILE = "campaign.json"
RUNS_FILE = "runs.jsonl"
_VERSION = 1


class CampaignError(ValueError):
    """A campaign that cannot run as asked (bad directory, another configuration, unreachable cluster)."""


def config_hash(cfg: DeploymentConfig) -> str:
    """SHA-256 (hex) of the resolved configuration: its file sections, the scenario by content."""
    sections = cfg.file_sections()
    world = dict(sections.get("world") or {})
    world.pop("scenario", None)
    sections["world"] = world
    data = {"sections": sections, "scenario": msgspec.to_builtins(cfg.scenario)}
    return hashlib.sha256(msgspec.json.encode(data, order="sorted")).hexdigest()


@dataclass(frozen=True)
class CampaignIdentity:
    """What makes two campaigns' rows comparable (module docstring)."""

    config_hash: str
    hot_fraction: float
    draw_params: DrawParams
    max_time_s: float
    takeoff_alt_m: float

    def to_json(self) -> dict[str, Any]:
        """Plain JSON data."""
        d = asdict(self)
        d["draw_params"] = asdict(self.draw_params)
        return d

    def differences(self, other: Mapping[str, Any]) -> list[str]:
        """What differs between this identity and a stored one, as ``key: stored -> this`` lines."""
        mine = self.to_json()
        out = []
        for key, value in mine.items():
            if other.get(key) != value:
                out.append(f"{key}: {other.get(key)!r} there, {value!r} now")
        return out


def read_rows(path: Path, *, repair: bool = False) -> list[dict[str, Any]]:
    """The rows of ``runs.jsonl`` at ``path`` (module docstring); [] when it does not exist.

    With ``repair`` a truncated last line is also cut off the file.

    Raises
    ------
    CampaignError
        A line before the last is not a JSON object.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    rows: list[dict[str, Any]] = []
    good_end = 0  # bytes of whole, valid lines
    lines = data.splitlines(keepends=True)
    for k, raw in enumerate(lines):
        if not raw.strip():
            good_end += len(raw)
            continue
        row = None
        if raw.endswith(b"\n"):  # a line without its newline was being written
            try:
                row = json.loads(raw)
            except ValueError:
                row = None
        if isinstance(row, dict) and "seed" in row:
            rows.append(row)
            good_end += len(raw)
            continue
        if k < len(lines) - 1:
            raise CampaignError(f"{path}: line {k + 1} is not a run's JSON row")
        log.warning("%s: ignoring the truncated last line (%d bytes): a run being written when the "
                    "campaign stopped", path, len(raw))
        if repair:
            with path.open("r+b") as f:
                f.truncate(good_end)
    return rows


class RunsFile:
    """``runs.jsonl`` open for appending: ``append(row)`` writes one line and flushes it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._f: IO[str] = path.open("a", encoding="utf-8")

    def append(self, row: Mapping[str, Any]) -> None:
        """Write ``row`` as one JSON line and push it to the file (flush and fsync)."""
        self._f.write(json.dumps(row, sort_keys=True, allow_nan=False) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        """Close the file."""
        self._f.close()


def check_campaign(out_dir: Path, identity: CampaignIdentity) -> None:
    """Raise ``CampaignError`` unless ``open_campaign`` would take ``out_dir`` for ``identity``.

    Reads only: a caller checks before it starts workers or reaches a cluster.
    """
    meta_path = out_dir / CAMPAIGN_FILE
    if out_dir.exists() and not out_dir.is_dir():
        raise CampaignError(f"{out_dir}: not a directory")
    if not meta_path.exists():
        if (out_dir / RUNS_FILE).exists():
            raise CampaignError(f"{out_dir}: {RUNS_FILE} without {CAMPAIGN_FILE}; not a campaign directory")
        return
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise CampaignError(f"{meta_path}: unreadable ({exc})") from None
    if not isinstance(meta, dict) or meta.get("version") != _VERSION:
        raise CampaignError(f"{meta_path}: not a campaign file of version {_VERSION}")
    diff = identity.differences(meta.get("identity") or {})
    if diff:
        what = "another configuration" if any(d.startswith("config_hash") for d in diff) else "other settings"
        raise CampaignError(f"{out_dir} holds a campaign started with {what} ({'; '.join(diff)}); "
                            "resume it with those or use another --out")


def open_campaign(out_dir: Path, identity: CampaignIdentity, *, source: str, runs: int,
                  first_seed: int, config: Mapping[str, Any] | None = None) -> list[dict[str, Any]]:
    """Start or resume the campaign in ``out_dir``: its rows so far (a truncated last one cut off).

    A new directory gets ``campaign.json``; an existing one must hold the same identity.
    ``config`` is what the report needs of the configuration (d1, d2, deadline, ...), kept there.

    Raises
    ------
    CampaignError
        ``out_dir`` is not a directory we can use, its ``campaign.json`` is unreadable or of
        another campaign (the message names what differs), or ``runs.jsonl`` is broken.
    """
    meta_path = out_dir / CAMPAIGN_FILE
    runs_path = out_dir / RUNS_FILE
    check_campaign(out_dir, identity)
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        meta["runs_requested"] = max(int(meta.get("runs_requested", 0)), runs)
        meta["updated_utc"] = datetime.now(UTC).isoformat(timespec="seconds")
    else:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CampaignError(f"{out_dir}: cannot create it ({exc.strerror})") from None
        now = datetime.now(UTC).isoformat(timespec="seconds")
        meta = {"version": _VERSION, "identity": identity.to_json(), "config_source": source,
                "config": dict(config or {}), "first_seed": first_seed, "runs_requested": runs,
                "created_utc": now, "updated_utc": now}
    tmp = meta_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    tmp.replace(meta_path)
    return read_rows(runs_path, repair=True)

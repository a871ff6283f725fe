"""Scenario files: the relay's impairments scripted over time, and the schedule they make.

A scenario is a TOML file of ``[[phase]]`` tables. Each phase applies to one link (or every
link when ``link`` is left out), to one direction or both, from ``from_s`` (default 0) until
``to_s`` (default: for ever), times in seconds since the relay started, and sets some of the
impairment keys::

    [[phase]]              # 20 % loss on mav2, both directions, from t = 20 s to 30 s
    link = "mav2"
    from_s = 20
    to_s = 30
    loss = 0.2

    [[phase]]              # mav2 down from t = 40 s to 45 s
    link = "mav2"
    from_s = 40
    to_s = 45
    down = true

Keys of a phase: ``link`` (a name given to ``--udp`` or ``--tcp``), ``direction``
(``"a_to_b"``, ``"b_to_a"`` or ``"both"``), ``from_s``, ``to_s`` and the impairment keys of
``Impairment``: ``loss``, ``delay_s``, ``jitter_s``, ``duplicate``, ``reorder``, ``reorder_s``,
``corrupt`` (numbers, ranges in ``core.LIMITS``) and ``down`` (boolean).

Layering: at any instant a link direction starts from the base impairment (the command line's
``--loss``, ``--delay`` ... flags, for every link), then every phase in force there, in file
order, overrides the keys it sets; a later phase wins. Keys a phase leaves out keep what the
layers below say.

Validation happens on load, before any socket opens: an unknown key, a value of the wrong type
or out of range, ``to_s`` not after ``from_s`` or a link that is not on the command line raises
``ScenarioError``, printed as ``FILE: KEY = VALUE: RULE`` (``phase[2].loss = 1.5: must be float <=
1.0``), as the project's deployment files are.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from radswarm_tools.impair.core import DIRECTIONS, IMPAIRMENT_KEYS, LIMITS, Direction, Impairment, Timeline

__all__ = ["MAX_TIME_S", "Phase", "ScenarioError", "Schedule", "load_scenario", "parse_scenario"]

MAX_TIME_S = 1e7
"""Latest ``from_s`` or ``to_s``, s (about 116 days): keeps infinities and typos out."""


def _bounded(key: str) -> Any:
    """The float type of impairment key ``key``, annotated with its range from ``LIMITS``."""
    lo, hi = LIMITS[key]
    return Annotated[float, msgspec.Meta(ge=lo, le=hi)]


class ScenarioError(ValueError):
    """A scenario that does not parse or breaks a rule: ``FILE: KEY = VALUE: RULE``.

    Parameters
    ----------
    where : str
        The file (or ``<scenario>``).
    key : str
        The dotted key, ``phase[i].name``.
    value : object
        The offending value.
    rule : str
        What the value must be.
    """

    def __init__(self, where: str, key: str, value: object, rule: str) -> None:
        self.where, self.key, self.value, self.rule = where, key, value, rule
        super().__init__(f"{where}: {key} = {value!r}: {rule}")


class Phase(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One ``[[phase]]``: some impairment keys, for one link and direction, over an interval.

    Attributes
    ----------
    link : str or None
        The link's name; None: every link.
    direction : {"both", "a_to_b", "b_to_a"}
        The direction(s) it applies to.
    from_s : float
        Start, s since the relay started, in [0, ``MAX_TIME_S``].
    to_s : float or None
        End (exclusive), s, after ``from_s``; None: for ever.
    loss, delay_s, jitter_s, duplicate, reorder, reorder_s, corrupt : float or None
        The impairment keys it sets (see ``Impairment``); None: left to the layers below.
    down : bool or None
        The link is out (True) or explicitly up (False); None: left to the layers below.
    """

    link: str | None = None
    direction: Literal["both", "a_to_b", "b_to_a"] = "both"
    from_s: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_TIME_S)] = 0.0
    to_s: Annotated[float, msgspec.Meta(gt=0.0, le=MAX_TIME_S)] | None = None
    loss: _bounded("loss") | None = None
    delay_s: _bounded("delay_s") | None = None
    jitter_s: _bounded("jitter_s") | None = None
    duplicate: _bounded("duplicate") | None = None
    reorder: _bounded("reorder") | None = None
    reorder_s: _bounded("reorder_s") | None = None
    corrupt: _bounded("corrupt") | None = None
    down: bool | None = None

    def applies_to(self, link: str, direction: Direction) -> bool:
        """Whether the phase is about ``link`` in ``direction``."""
        return self.link in (None, link) and self.direction in ("both", direction)

    def in_force(self, t: float) -> bool:
        """Whether ``t`` (s since the relay started) lies in [``from_s``, ``to_s``)."""
        return self.from_s <= t and (self.to_s is None or t < self.to_s)

    def over(self, imp: Impairment) -> Impairment:
        """``imp`` with the keys this phase sets replaced."""
        changes = {k: v for k in IMPAIRMENT_KEYS if (v := getattr(self, k)) is not None}
        return dataclasses.replace(imp, **changes) if changes else imp


class _File(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    phase: tuple[Phase, ...] = ()


@dataclass(frozen=True)
class Schedule:
    """The base impairment and the phases over it: every link direction's timeline.

    Attributes
    ----------
    base : Impairment
        What every link does in both directions when no phase says otherwise.
    phases : tuple of Phase
        The scenario's phases, in file order (a later one wins where they overlap).
    """

    base: Impairment = field(default_factory=Impairment)
    phases: tuple[Phase, ...] = ()

    def timeline(self, link: str, direction: Direction) -> Timeline:
        """The impairment of ``link`` in ``direction`` over time."""
        mine = [p for p in self.phases if p.applies_to(link, direction)]
        cuts = sorted({0.0, *(p.from_s for p in mine), *(p.to_s for p in mine if p.to_s is not None)})
        values = []
        for s in cuts:
            imp = self.base
            for p in mine:
                if p.in_force(s):
                    imp = p.over(imp)
            values.append(imp)
        return Timeline(tuple(cuts), tuple(values))


_PATH_RE = re.compile(r"\.([^.\[\]]+)|\[(\d+)\]")


def _lookup(raw: Any, parts: list[str | int]) -> Any:
    for part in parts:
        try:
            raw = raw[part]
        except (KeyError, IndexError, TypeError):
            return "<missing>"
    return raw


def _dotted(parts: list[str | int]) -> str:
    out = ""
    for part in parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out or "<top level>"


def _from_validation(where: str, raw: Any, msg: str) -> ScenarioError:
    """A ``msgspec.ValidationError`` message (``REASON - at `$.phase[0].loss```) as ``KEY = VALUE: RULE``."""
    reason, _, at = msg.partition(" - at `")
    parts: list[str | int] = [int(i) if i else name
                              for name, i in _PATH_RE.findall(at.rstrip("`").removeprefix("$"))]
    m = re.match(r"Object contains unknown field `(.+)`", reason)
    if m:
        parts.append(m.group(1))
        known = _File.__struct_fields__ if len(parts) == 1 else Phase.__struct_fields__
        return ScenarioError(where, _dotted(parts), _lookup(raw, parts),
                             f"unknown key; known keys here: {', '.join(known)}")
    if reason.startswith("Invalid enum value"):
        rule = f"must be one of {', '.join(map(repr, ('both', *DIRECTIONS)))}"
    else:
        rule = re.sub(r"^Expected ", "must be ", reason).replace("`", "").replace(" | null", "")
        if parts == ["phase"]:
            rule += " (write each phase as a [[phase]] table)"
    return ScenarioError(where, _dotted(parts), _lookup(raw, parts), rule)


def parse_scenario(text: str | bytes, *, where: str = "<scenario>",
                   links: Collection[str] | None = None) -> tuple[Phase, ...]:
    """Parse and validate a scenario.

    Parameters
    ----------
    text : str or bytes
        The TOML document.
    where : str
        The name errors give for the document (its file).
    links : collection of str, optional
        The links the relay runs; a phase naming another is an error. None: not checked.

    Returns
    -------
    tuple of Phase
        The phases, in file order.

    Raises
    ------
    ScenarioError
        On the first broken rule, naming the key, the value and the rule.
    """
    try:
        raw = msgspec.toml.decode(text)
    except msgspec.DecodeError as exc:
        raise ScenarioError(where, "<toml>", "<document>", f"not valid TOML: {exc}") from None
    try:
        phases = msgspec.convert(raw, _File).phase
    except msgspec.ValidationError as exc:
        raise _from_validation(where, raw, str(exc)) from None
    for i, p in enumerate(phases):
        if p.to_s is not None and p.to_s <= p.from_s:
            raise ScenarioError(where, f"phase[{i}].to_s", p.to_s, f"must be after from_s ({p.from_s!r})")
        if links is not None and p.link is not None and p.link not in links:
            known = ", ".join(sorted(links)) or "none"
            raise ScenarioError(where, f"phase[{i}].link", p.link,
                                f"no such link on the command line (links: {known})")
    return phases


def load_scenario(path: str | Path, links: Collection[str] | None = None) -> tuple[Phase, ...]:
    """Read, parse and validate a scenario file; see ``parse_scenario``.

    Raises
    ------
    ScenarioError
        When the file cannot be read or breaks a rule.
    """
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise ScenarioError(str(p), "<file>", str(p), f"cannot be read: {exc.strerror}") from None
    return parse_scenario(text, where=str(p), links=links)

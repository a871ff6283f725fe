"""``gcs config`` subcommands: ``check FILE`` and ``show FILE``.

Every invalid file prints one ``error: FILE: KEY = VALUE: RULE`` line on stderr
and exits with code 2. ``load_or_exit`` gives other commands (``gcs serve``,
``gcs demo``) the same behaviour before they open any link.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from gcs.config import ConfigError, DeploymentConfig, load_config

__all__ = ["CONFIG_ERROR_EXIT", "config_app", "load_or_exit", "render_toml"]

CONFIG_ERROR_EXIT = 2
"""Exit code of every command given an invalid configuration."""

config_app = typer.Typer(help="Check and show deployment configuration files.", no_args_is_help=True)

_FileArg = Annotated[Path, typer.Argument(help="Deployment TOML file.", show_default=False)]


def load_or_exit(path: str | Path) -> DeploymentConfig:
    """``load_config``, or print the error (and nothing else) on stderr and exit with code 2."""
    try:
        return load_config(path)
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(CONFIG_ERROR_EXIT) from None


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        # JSON string escapes are valid TOML basic-string escapes.
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def render_toml(cfg: DeploymentConfig) -> str:
    """The resolved configuration as TOML that ``load_config`` reads back to the same values.

    Defaults are marked ``# default``; the signing key appears as its file and
    fingerprint only, never its bytes.
    """
    data = cfg.file_sections()
    lines = [f"# resolved configuration of {cfg.source}"]
    lines.append(f"# earliest feasible deadline (optimistic estimate): {cfg.earliest_deadline_s:.4g} s")
    lines += [f"# warning: {w}" for w in cfg.warnings]

    def entry(dotted: str, key: str, value: Any) -> str:
        line = f"{key} = {_toml_value(value)}"
        if dotted in cfg.defaulted:
            line += "  # default"
        return line

    sections = [(k, v) for k, v in data.items() if isinstance(v, dict)]
    for key, value in data.items():
        if not isinstance(value, dict | list):
            lines.append(entry(key, key, value))
    for i, vehicle in enumerate(data["vehicles"]):
        lines += ["", "[[vehicles]]"]
        lines += [entry(f"vehicles[{i}].{k}", k, v) for k, v in vehicle.items()]
    for name, section in sections:
        lines += ["", f"[{name}]"]
        if name == "signing":
            if cfg.signing_key is None:
                lines.append("# key_file not set: links are unsigned")
                continue
            lines.append(f"{entry('signing.key_file', 'key_file', section['key_file'])}"
                         f"  # fingerprint {cfg.signing_key.fingerprint}")
            continue
        lines += [entry(f"{name}.{k}", k, v) for k, v in section.items()]
    return "\n".join(lines) + "\n"


@config_app.command("check")
def check(file: _FileArg) -> None:
    """Validate FILE: one OK line with a summary (exit 0), or the first broken rule (exit 2)."""
    cfg = load_or_exit(file)
    for w in cfg.warnings:
        typer.echo(f"warning: {w}", err=True)
    signing = f"signed (key {cfg.signing_key.fingerprint})" if cfg.signing_key else "unsigned"
    typer.echo(
        f"OK {file}: fleet {cfg.fleet!r}, {len(cfg.vehicles)} vehicle(s) (sysids "
        f"{', '.join(map(str, cfg.sysids))}), world {cfg.scenario.name!r}, deadline "
        f"{cfg.detection.deadline_s:g} s (earliest feasible >= {cfg.earliest_deadline_s:.3g} s), "
        f"links {signing}, {len(cfg.warnings)} warning(s)"
    )


@config_app.command("show")
def show(file: _FileArg) -> None:
    """Print FILE's resolved values, defaults included, as TOML; the signing key is redacted."""
    typer.echo(render_toml(load_or_exit(file)), nl=False)

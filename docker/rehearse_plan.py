"""docker/rehearse.sh's compose reader: the stack's services as ``podman run`` arguments.

Run inside the radswarm image (it has PyYAML, a dependency of ``distributed``), on the compose
files themselves, so the rehearsal flies exactly their commands, mounts and start order;
neither podman 4.3 nor a registry-less host has a compose implementation to do it. Prints one
line per service in start order: ``NAME<TAB>KIND<TAB>ARGS``, ARGS shell-quoted for the
``podman run`` (or ``docker run``) that starts it, KIND ``once`` for a service others wait on to
complete (the credentials), else ``service``.

What the rehearsal changes, and why:

- the ``zenohd`` service runs ``gcs router`` in the radswarm image: the official
  ``eclipse/zenoh`` image cannot be pulled here. It is the same router: the access control of
  the deployment file the ``credentials`` service mounts, on the ports and plain interface of
  credentials.sh's ``router-config`` line;
- ``--source-intensity`` of every vehicle is ``--source-intensity`` given here, so that the
  simulated source is the config's (rehearse.sh strengthens both, to decide within seconds);
- ``./FILE`` binds come from ``--files`` where a file of that name is there (the strengthened
  configs, the generated signing key), else from the compose file's own directory;
- no port is published on the host (7447 may be another router's) and named volumes and
  container names carry ``--prefix``, so runs side by side do not meet.
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
from pathlib import Path, PurePosixPath
from typing import Any

import yaml

ROUTER_IMAGE_SERVICE = "zenohd"
ROUTER_LISTEN = ["--listen", "tls/0.0.0.0:7447", "--plain", "tcp/0.0.0.0:7448", "--plain-interface", "eth0"]
"""As credentials.sh's ``gcs router-config`` line (tests/test_docker_files.py checks it)."""
CONFIG_IN_CONTAINER = "/etc/radswarm/gcs.toml"


def _merge(base: dict[str, Any], overlay: dict[str, Any]) -> dict[str, Any]:
    """Compose's merge of one service: scalars and ``command`` replaced, ``volumes`` by target."""
    merged = {**base, **overlay}
    if "volumes" in overlay:
        by_target = {v.split(":")[1]: v for v in base.get("volumes", [])}
        by_target.update({v.split(":")[1]: v for v in overlay["volumes"]})
        merged["volumes"] = list(by_target.values())
    return merged


def _seconds(text: str) -> int:
    m = re.fullmatch(r"(\d+)s", str(text))
    if not m:
        raise SystemExit(f"rehearse_plan: stop_grace_period {text!r} is not N s")
    return int(m.group(1))


def _interpolate(arg: str, env: dict[str, str]) -> str:
    def value(m: re.Match[str]) -> str:
        name = m.group(1)
        if name not in env:
            raise SystemExit(f"rehearse_plan: ${{{name}}} is not set")
        return env[name]
    return re.sub(r"\$\{(\w+)(?::?[?-][^}]*)?\}", value, arg)


def _order(services: dict[str, Any]) -> list[str]:
    done: list[str] = []

    def visit(name: str, path: tuple[str, ...]) -> None:
        if name in done:
            return
        if name in path:
            raise SystemExit(f"rehearse_plan: depends_on cycle {path}")
        for dep in services[name].get("depends_on", {}):
            visit(dep, (*path, name))
        done.append(name)

    for name in services:
        visit(name, ())
    return done


def plan(files: list[Path], *, prefix: str, bind_dir: PurePosixPath, files_dir: PurePosixPath,
         local_files: set[str], env: dict[str, str], source_intensity: str, image: str) -> list[str]:
    services: dict[str, Any] = {}
    for f in files:
        for name, svc in yaml.safe_load(f.read_text())["services"].items():
            services[name] = _merge(services.get(name, {}), svc)
    waited_on = {dep for s in services.values() for dep, cond in s.get("depends_on", {}).items()
                 if cond.get("condition") == "service_completed_successfully"}
    lines = []
    for name in _order(services):
        svc = services[name]
        command = [_interpolate(a, env) for a in svc["command"]]
        volumes = list(svc.get("volumes", []))
        if name == ROUTER_IMAGE_SERVICE:
            # The deployment file credentials.sh made the router's configuration from (the overlay
            # leaves it alone: the signed team is the same, and its key is no router's business).
            config = next(v for v in services["credentials"]["volumes"]
                          if v.split(":")[1] == CONFIG_IN_CONTAINER)
            volumes.append(config)
            command = ["gcs", "router", CONFIG_IN_CONTAINER, *ROUTER_LISTEN]
            svc = {**services["gcs"], **{k: v for k, v in svc.items() if k in ("init",)}}
        if "--source-intensity" in command:
            command[command.index("--source-intensity") + 1] = source_intensity
        args = ["--name", f"{prefix}-{name}", "--network", prefix, "--network-alias", name]
        if svc.get("init"):
            args.append("--init")
        if "stop_signal" in svc:
            args += ["--stop-signal", svc["stop_signal"]]
        if "stop_grace_period" in svc:
            args += ["--stop-timeout", str(_seconds(svc["stop_grace_period"]))]
        for volume in volumes:
            source, target, *mode = volume.split(":")
            if source.startswith("./"):
                rel = source[2:]
                host = files_dir / rel if rel in local_files else bind_dir / rel
                source = str(host)
            else:
                source = f"{prefix}-{source}"
            args += ["--volume", ":".join([source, target, *mode])]
        args += [image, *command]
        kind = "once" if name in waited_on else "service"
        lines.append(f"{name}\t{kind}\t{shlex.join(args)}")
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("compose", nargs="+", type=Path, help="compose.yaml, then any overlay")
    p.add_argument("--prefix", required=True)
    p.add_argument("--bind-dir", required=True, type=PurePosixPath,
                   help="the host path of the compose files' directory")
    p.add_argument("--files-dir", required=True, type=PurePosixPath,
                   help="the host path of the run's own files")
    p.add_argument("--local-file", action="append", default=[],
                   help="a ./FILE bind served from --files-dir (repeatable)")
    p.add_argument("--env", action="append", default=[], help="NAME=VALUE for ${NAME} in commands")
    p.add_argument("--source-intensity", required=True)
    p.add_argument("--image", required=True)
    a = p.parse_args()
    env = dict(e.split("=", 1) for e in a.env)
    for line in plan(a.compose, prefix=a.prefix, bind_dir=a.bind_dir, files_dir=a.files_dir,
                     local_files=set(a.local_file), env=env, source_intensity=a.source_intensity,
                     image=a.image):
        print(line)


if __name__ == "__main__":
    sys.exit(main())

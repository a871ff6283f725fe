"""The import rules of docs/architecture.md ("Packages and import rules") hold, as import-linter contracts.

The contracts live in pyproject.toml (``[tool.importlinter]``). The second test plants a forbidden
import in a copy of the tree and checks that the same contracts catch it, so a contract that no
longer matches the layout cannot pass silently.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT = [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
        "sys.exit(lint_imports_command())"]


def _lint(cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(LINT, cwd=cwd, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(cwd), "PATH": "/usr/bin:/bin"})


def test_contracts_are_kept() -> None:
    out = _lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout
    assert out.stdout.count(" KEPT") == 6


@pytest.mark.parametrize(("module", "line", "contract"), [
    ("gcs/core/detection.py", "import zenoh", "gcs.core is pure"),
    ("gcs/core/station.py", "import gcs.service.links", "gcs.core is pure"),
    ("gcs/service/links.py", "import sitl_sim.dynamics", "only the lockstep harness imports sitl_sim"),
    ("protocol/frames.py", "import gcs.config", "protocol is the contract"),
    ("gcs/config.py", "import gcs.cli", "gcs layers"),
])
def test_a_planted_violation_is_caught(tmp_path: Path, module: str, line: str, contract: str) -> None:
    for pkg in ("protocol", "gcs", "sitl_sim", "radswarm_tools"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    with (tmp_path / module).open("a") as f:
        f.write(f"\n{line}  # planted by the test\n")
    out = _lint(tmp_path)
    assert out.returncode != 0
    assert contract in out.stdout.split("Broken contracts")[-1], out.stdout

"""Shared fixtures: small positions files and small simulated sessions."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from cbm.lights import hemisphere
from rig.positions import positions_yaml

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def positions8(tmp_path: Path) -> Path:
    p = tmp_path / "pos8.yaml"
    p.write_text(positions_yaml(hemisphere(8), settle_s=0.0))
    return p


def run_cli(prog: str, *args: str, env: dict[str, str] | None = None, cwd: Path | None = None,
            timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run `python -m rig|cbm ARGS` in a subprocess (real exit codes, real signals)."""
    e = {**os.environ, **(env or {})}
    e.pop("CBM_RIG_DEBUG", None)
    return subprocess.run([sys.executable, "-m", prog, *args], capture_output=True, text=True, env=e,
                          cwd=cwd, timeout=timeout)


def load_bench(script: str) -> ModuleType:
    """A bench/ script imported as the module ``bench.NAME`` (bench/ is a package)."""
    return importlib.import_module(f"bench.{Path(script).stem}")

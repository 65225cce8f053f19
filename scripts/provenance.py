"""Provenance of a result file: command, code commit, clean-tree flag, machine, versions."""

from __future__ import annotations

import datetime as _dt
import platform
import subprocess
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from scripts.compare import machine_description

__all__ = ["provenance"]

REPO_ROOT = Path(__file__).resolve().parents[1]
_PACKAGES = ("numpy", "mujoco", "gymnasium", "proxsuite", "stable-baselines3", "torch")


def _git(*args: str) -> str:
    try:
        return subprocess.run(
            ["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def provenance(command: Sequence[str]) -> dict[str, Any]:
    """What a committed result file must say about how it was made."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    dirty = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "command": " ".join(command),
        "commit": _git("rev-parse", "HEAD") or "unknown",
        "clean_tree": not dirty,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_description(),
        "python": platform.python_version(),
        "versions": versions,
    }

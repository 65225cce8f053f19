"""Provenance of a result file: command, code commit, clean-tree flag, machine, versions, and the
source fingerprint that keys the stored compare cells."""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import platform
import subprocess
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = [
    "code_fingerprint",
    "git_describe",
    "machine_description",
    "provenance",
    "script_arguments",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
_PACKAGES = ("numpy", "mujoco", "gymnasium", "proxsuite", "stable-baselines3", "torch")


def _git(*args: str) -> str:
    try:
        return subprocess.run(
            ["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def code_fingerprint() -> str:
    """Hash of the sources a cell's result depends on (env, filters, agents with the component
    registry, the cell runner :mod:`scripts.cell`, and the checkpoints), so stored cells are
    recomputed after the code changes: 12 hex digits."""
    h = hashlib.sha256()
    for pkg in ("panda_ilc_env", "safety_filter", "agents"):
        for path in sorted((REPO_ROOT / pkg).rglob("*")):
            if path.suffix in (".py", ".xml") and "__pycache__" not in path.parts:
                h.update(path.relative_to(REPO_ROOT).as_posix().encode())
                h.update(path.read_bytes())
    h.update((REPO_ROOT / "scripts" / "cell.py").read_bytes())
    ckpt = REPO_ROOT / "checkpoints"
    for path in sorted(ckpt.rglob("*")) if ckpt.is_dir() else []:
        # The checkpoint itself, not the training logs that grow while a run is going.
        if path.is_file() and path.suffix in (".zip", ".json", ".pkl") and "logs" not in path.parts:
            h.update(path.relative_to(REPO_ROOT).as_posix().encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:12]


def git_describe() -> str:
    """Short commit of the working tree, with "+dirty" when it has uncommitted changes
    ("unknown" outside a git checkout)."""
    head = _git("rev-parse", "--short", "HEAD")
    if not head:
        return "unknown"
    return head + ("+dirty" if _git("status", "--porcelain", "--untracked-files=no") else "")


def machine_description() -> str:
    """CPU model, core count, OS, Python and MuJoCo versions: quoted next to every timing."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import mujoco

        mj = mujoco.__version__
    except ImportError:  # pragma: no cover - mujoco is a core dependency
        mj = "?"
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, MuJoCo {mj}"
    )


def script_arguments(args: Any, subcommand: str) -> list[str]:
    """The command-line arguments of a run of ``subcommand``, whether it came through
    ``panda-ilc SUBCOMMAND ...`` (whose ``args.argv`` starts with the subcommand) or through
    ``python -m scripts.SUBCOMMAND ...``."""
    argv = list(getattr(args, "argv", None) or [])
    return argv[1:] if argv[:1] == [subcommand] else argv


def provenance(command: Sequence[str]) -> dict[str, Any]:
    """What a committed result file must say about how it was made."""
    versions: dict[str, str | None] = {}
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

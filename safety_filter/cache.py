"""Where the compiled control steps are cached on disk.

``NUMBA_CACHE_DIR`` when the user set it; else the user's cache directory
(``$XDG_CACHE_HOME/panda-ilc/numba``, by default ``~/.cache/panda-ilc/numba``), so that a
read-only package directory (a system install, a container image) still caches; None when no
such directory can be created and written, and the steps are then compiled in memory only
(each process compiles once).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["cache_root"]

_ROOT: list[str | None] = []


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError:
        return False
    return True


def cache_root() -> str | None:
    """The cache directory of the compiled steps (created if needed), or None (see the module
    docstring); decided once per process."""
    if _ROOT:
        return _ROOT[0]
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given:
        candidates = [Path(given)]
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        home = Path(xdg) if xdg else Path.home() / ".cache"
        candidates = [home / "panda-ilc" / "numba"]
    root = next((str(p) for p in candidates if _writable(p)), None)
    _ROOT.append(root)
    return root

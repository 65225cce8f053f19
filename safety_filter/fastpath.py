"""When the compiled fast path runs: a cold start that does not wait for the compiler.

numba compiles the control steps (:func:`safety_filter.compilation.compiled`) on their first
call, about 10 s for the filter, the env and the fused loop together, and caches the machine
code under :func:`safety_filter.cache.cache_root` so that later processes load it in a fraction
of a second. This module decides when that compilation runs, without importing numba:

* A cache that holds this source's compiled code (:func:`status` ``"ready"``: a marker written
  after a complete :func:`warm_up`, keyed by the package's sources and the numba, llvmlite and
  Python versions) is used at once.
* A cold cache is, by default (``PANDA_ILC_COMPILE=background``), filled by a low-priority
  background process while ``backend="auto"`` runs the Python path (numba holds the GIL while it
  compiles: a thread would stall the caller). The fused loop takes the compiled path at its next
  iteration once the cache is ready, a filter at its next iteration start: the same state, the
  same numbers (the two backends run one source, bit for bit). ``inline`` compiles in the calling
  process (the first compiled call waits); ``off`` keeps ``"auto"`` on the Python path. An
  explicit ``backend="numba"`` compiles in the calling process when the cache is cold (or waits
  for the background compilation running).
* No writable cache location: ``"auto"`` runs the Python path; ``backend="numba"`` compiles in
  memory for the process (:func:`~safety_filter.compilation.compiled` does so). Either way one
  line says so.

The compilation always runs in a process of its own, :data:`WARM_UP_MODULE` (the public paths a
user runs, on tiny problems), so that this module imports none of the components. The user is
told once per process when compilation runs and where the cache is
(:class:`~safety_filter.errors.CompilationWarning`). ``python -m safety_filter.fastpath``
compiles ahead of time and prints the cache's location and state.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import os
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from functools import lru_cache
from pathlib import Path
from typing import IO, Literal, NamedTuple

from safety_filter.cache import cache_root
from safety_filter.errors import CompilationWarning, ConfigurationError

__all__ = [
    "COMPILE_MODES",
    "ENV_VAR",
    "WARM_UP_MODULE",
    "CompileMode",
    "Gate",
    "Status",
    "compile_mode",
    "compile_now",
    "fill_cache",
    "gate",
    "status",
]

CompileMode = Literal["background", "inline", "off"]
COMPILE_MODES: tuple[str, ...] = ("background", "inline", "off")
ENV_VAR = "PANDA_ILC_COMPILE"
"""The environment variable that chooses the :data:`CompileMode` (default ``background``)."""

Status = Literal["ready", "compiling", "cold", "failed", "unavailable"]

_PACKAGES = ("safety_filter", "panda_ilc_env", "agents")
"""The packages whose sources key the marker (a compiled step reaches into all three)."""
_ROOT = Path(__file__).resolve().parent.parent
_MARKER = "panda-ilc-compiled-{key}.json"
_FAILED = "panda-ilc-failed-{key}.txt"
_LOCK = "panda-ilc-compile.lock"
_LOG = "panda-ilc-compile.log"
_WARMING = "PANDA_ILC_WARMING"
"""Set in the warm-up process: its compiled calls compile (and cache) at once."""
WARM_UP_MODULE = "agents.warm_up"
"""The module ``python -m`` runs to compile every step (a name, not an import: the components
import this module)."""
_WAIT_S = 300.0
"""How long an explicit ``backend="numba"`` waits for another process's compilation before
compiling itself."""


class Gate(NamedTuple):
    """What :func:`gate` decides for a caller about to use compiled code."""

    ok: bool
    """The compiled code can run now (loaded from the cache, or compiled here)."""
    reason: str | None
    """Why not (None when ok)."""
    lasting: bool
    """Whether the reason holds for the rest of the process (numba broken, no cache, mode
    ``off``) rather than until the background compilation ends."""
    broken: bool = False
    """Whether compiling failed (an error, not a choice or a missing cache)."""


_lock = threading.RLock()
_warned: set[str] = set()
_background: subprocess.Popen[bytes] | None = None


# ---------------------------------------------------------------------------- the marker
@lru_cache(maxsize=1)
def _key() -> str:
    """The sources and versions the compiled code depends on, hashed."""
    h = hashlib.sha256()
    for name in ("numba", "llvmlite"):
        try:
            h.update(importlib.metadata.version(name).encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(b"-")
    h.update(sys.version.encode())
    for pkg in _PACKAGES:
        for f in sorted((_ROOT / pkg).glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _dir() -> Path | None:
    root = cache_root()
    return None if root is None else Path(root)


def _failed(where: Path) -> str | None:
    """The error a previous warm-up of this source failed with, or None."""
    f = where / _FAILED.format(key=_key())
    try:
        error = f.read_text().strip().splitlines()[-1]
    except (OSError, IndexError):
        return None
    return f"{error} (kept in {f}: delete it to try again)"


@contextlib.contextmanager
def _file_lock(where: Path, blocking: bool, timeout: float = _WAIT_S) -> Iterator[bool]:
    """Hold the compile lock in ``where`` (True) or, non-blocking, report it taken (False)."""
    try:
        import fcntl
    except ImportError:  # no advisory locks (Windows): compile without one
        yield True
        return
    fh: IO[bytes] = open(where / _LOCK, "ab")
    try:
        deadline = time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                got = True
                break
            except OSError:
                if not blocking or time.monotonic() > deadline:
                    got = False
                    break
                time.sleep(0.2)
        try:
            yield got
        finally:
            if got:
                fcntl.flock(fh, fcntl.LOCK_UN)
    finally:
        fh.close()


def status() -> Status:
    """The state of the compiled code for this source: ``ready`` (loads without compiling),
    ``compiling`` (a process holds the compile lock), ``cold``, ``failed`` (a warm-up of this
    source failed) or ``unavailable`` (no writable cache location)."""
    where = _dir()
    if where is None:
        return "unavailable"
    if (where / _MARKER.format(key=_key())).is_file():
        return "ready"
    if _failed(where) is not None:
        return "failed"
    with _file_lock(where, blocking=False) as free:
        return "cold" if free else "compiling"


def _write_marker(where: Path) -> None:
    # other sources' markers stay (another install may share the cache); month-old ones go
    for old in where.glob(_MARKER.format(key="*")):
        with contextlib.suppress(OSError):
            if time.time() - old.stat().st_mtime > 30 * 86400:
                old.unlink()
    versions = {}
    for name in ("numba", "llvmlite"):
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            versions[name] = importlib.metadata.version(name)
    marker = where / _MARKER.format(key=_key())
    tmp = marker.with_suffix(".tmp")
    tmp.write_text(json.dumps({"key": _key(), "versions": versions, "time": time.time()}))
    tmp.replace(marker)


# ---------------------------------------------------------------------------- messages
def _notify(kind: str, message: str) -> None:
    """Warn once per process per ``kind``, pointing at the first caller outside the package."""
    if kind in _warned:
        return
    _warned.add(kind)
    level, frame = 2, sys._getframe(1)  # stacklevel 2 is the caller of this function
    roots = tuple(str(_ROOT / p) for p in _PACKAGES)
    while frame is not None and frame.f_code.co_filename.startswith(roots):
        level += 1
        frame = frame.f_back  # type: ignore[assignment]
    warnings.warn(message, CompilationWarning, stacklevel=level)


def compile_mode() -> CompileMode:
    """The mode ``PANDA_ILC_COMPILE`` chooses (default ``background``).

    Raises:
        ConfigurationError: an unknown value (the valid ones are listed).
    """
    value = os.environ.get(ENV_VAR, "background").strip().lower() or "background"
    if value not in COMPILE_MODES:
        raise ConfigurationError(
            f"{ENV_VAR}={value!r} is not a compile mode; valid: {', '.join(COMPILE_MODES)}"
        )
    return value  # type: ignore[return-value]


# ---------------------------------------------------------------------------- the gate
def gate(explicit: bool = False) -> Gate:
    """Whether compiled code may run now, getting it ready as the mode says.

    ``explicit`` (the caller asked for ``backend="numba"``): compile in this process if the
    cache is cold (in memory when there is no cache). Otherwise (``"auto"``): a ready cache is
    used; a cold one starts the background compilation (or compiles here in the ``inline``
    mode) and the reason does not last.

    Raises:
        ConfigurationError: an unknown ``PANDA_ILC_COMPILE``.
    """
    with _lock:
        if os.environ.get(_WARMING) == "1":  # the warm-up itself
            return Gate(True, None, True)
        mode = compile_mode()
        if not explicit and mode == "off":
            return Gate(False, f"{ENV_VAR}=off: the compiled path is not used", True)
        where = _dir()
        if where is None:
            if explicit:
                _notify(
                    "memory",
                    "panda-ilc: no writable cache for compiled code: compiling the fast path in "
                    "memory for this process (~10 s each time); set NUMBA_CACHE_DIR to a "
                    "writable directory to keep it",
                )
                return Gate(True, None, True)
            _notify(
                "nowhere",
                "panda-ilc: no writable cache for compiled code (NUMBA_CACHE_DIR or "
                "~/.cache/panda-ilc): the Python path runs; set NUMBA_CACHE_DIR to a writable "
                "directory for the compiled one",
            )
            return Gate(False, "no writable cache location for compiled code", True)
        failed = _failed(where)
        if failed is not None:
            return Gate(False, f"compiling failed: {failed}", True, True)
        marker = where / _MARKER.format(key=_key())
        if marker.is_file():
            return Gate(True, None, True)
        if explicit or mode == "inline":
            error = _compile_here(where)
            return Gate(True, None, True) if error is None else Gate(False, error, True, True)
        _spawn(where)
        _notify(
            "background",
            "panda-ilc: compiling the fast path once in the background (~10 s; cached in "
            f"{where}); the Python path runs until it is ready",
        )
        assert _background is not None
        code = _background.poll()  # also reaps it
        if code is not None and not marker.is_file() and status() != "compiling":
            # it ended without a cache and nobody else is compiling: do not wait for it
            return Gate(
                False,
                f"the background compilation exited ({code}) without filling the cache; its "
                f"log: {where / _LOG}",
                True,
                True,
            )
        return Gate(False, "the compiled code is being built in the background", False)


def _log(where: Path) -> IO[bytes]:
    """The compile log, appended to (started afresh past 1 MB)."""
    path = where / _LOG
    big = path.is_file() and path.stat().st_size > 1_000_000
    return open(path, "wb" if big else "ab")


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env[_WARMING] = "1"
    env["PYTHONPATH"] = os.pathsep.join(
        [str(_ROOT), *filter(None, env.get("PYTHONPATH", "").split(os.pathsep))]
    )
    return env


def _spawn(where: Path) -> None:
    """Start the background warm-up (once per process)."""
    global _background
    if _background is not None:
        return
    log = _log(where)
    try:
        _background = subprocess.Popen(
            [sys.executable, "-m", WARM_UP_MODULE, "--background"],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=_child_env(),
            cwd=str(_ROOT),
            start_new_session=True,  # it finishes (and fills the cache) if the caller exits
        )
    finally:
        log.close()


def _compile_here(where: Path) -> str | None:
    """Fill the cache while the caller waits (or wait for the process filling it); the error,
    or None."""
    marker = where / _MARKER.format(key=_key())
    with _file_lock(where, blocking=False) as free:
        if free:
            _notify("inline", f"panda-ilc: compiling the fast path once, ~10 s; cached in {where}")
            with _log(where) as log:
                done = subprocess.run(
                    [sys.executable, "-m", WARM_UP_MODULE],
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=_child_env(),
                    cwd=str(_ROOT),
                )
            if done.returncode != 0:
                return f"the warm-up exited with {done.returncode} (its log: {where / _LOG})"
            _write_marker(where)
            return None
    _notify(
        "wait",
        f"panda-ilc: waiting for the fast path's compilation in another process (cached in "
        f"{where})",
    )
    with _file_lock(where, blocking=True):
        pass
    return None if marker.is_file() else _compile_here(where)


def compile_now() -> Path:
    """Compile the steps into the cache now (ahead of time); the cache directory.

    Raises:
        ConfigurationError: no writable cache location, or compiling failed (the error).
    """
    with _lock:
        where = _dir()
        if where is None:
            raise ConfigurationError(
                "no writable cache for compiled code (NUMBA_CACHE_DIR or ~/.cache/panda-ilc): "
                "nothing to compile ahead of time; set NUMBA_CACHE_DIR to a writable directory"
            )
        error = _compile_here(where)
    if error is not None:
        raise ConfigurationError(f"compiling the fast path failed: {error}")
    return where


def fill_cache(warm_up: Callable[[], object]) -> int:
    """The background process's work (:data:`WARM_UP_MODULE` ``--background``): one at a time
    and at low priority, run ``warm_up`` and write the marker, or keep its failure for the
    processes waiting on it; the exit code."""
    with contextlib.suppress(OSError, AttributeError):
        os.nice(10)
    where = _dir()
    if where is None:
        return 1
    with _file_lock(where, blocking=False) as free:
        if not free or (where / _MARKER.format(key=_key())).is_file():
            return 0
        t0 = time.perf_counter()
        try:
            warm_up()
        except Exception as exc:  # kept for the parent, which then stops trying
            (where / _FAILED.format(key=_key())).write_text(f"{type(exc).__name__}: {exc}\n")
            raise
        _write_marker(where)
        print(f"panda-ilc: compiled in {time.perf_counter() - t0:.1f} s into {where}")
    return 0


def _main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m safety_filter.fastpath",
        description="Compile panda-ilc's steps into the cache now (ahead of time) and say where "
        "it is; --status only says where it is and whether it is ready.",
    )
    p.add_argument("--status", action="store_true", help="do not compile; print the state")
    a = p.parse_args(argv)
    if not a.status:
        t0 = time.perf_counter()
        compile_now()
        print(f"compiled (or loaded) in {time.perf_counter() - t0:.1f} s")
    print(f"cache: {_dir() or 'none (in memory)'}; status: {status()}")
    return 0


if __name__ == "__main__":
    # run in the package's module, not in a second copy of it named __main__
    from safety_filter import fastpath

    sys.exit(fastpath._main(sys.argv[1:]))

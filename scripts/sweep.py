"""The resumable cell runner behind ``panda-ilc compare`` and ``panda-ilc reproduce``.

A sweep is a list of *cells*; a cell is a JSON-serialisable config dict and a picklable function
``fn(config) -> result dict``. Each finished cell is stored as its own JSON file (plus, optionally,
an NPZ of arrays) whose name holds a hash of the full config, written atomically (a temp file in
the same directory, then :func:`os.replace`). A rerun loads every valid stored cell and runs only
the missing ones, so an interrupted sweep loses at most the cells that were running. A file that
does not parse, whose stored config or key does not match, or whose arrays are missing is not
trusted: the cell is recomputed.

Cells run in this process (``workers=1``), in a :class:`~concurrent.futures.ProcessPoolExecutor`
(``workers > 1``), or on a Ray cluster (``use_ray=True``; Ray is the optional ``[sweep]`` extra and
is imported only then). In every case the driver writes the files as results come back, so
workers need no shared file system.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import re
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ARRAYS_KEY",
    "SCHEMA_VERSION",
    "CellOutcome",
    "CellUnavailable",
    "SweepError",
    "SweepSummary",
    "cell_key",
    "cell_paths",
    "load_cell",
    "map_jobs",
    "progress",
    "prune",
    "run_sweep",
    "write_cell",
]

SCHEMA_VERSION = 1
"""Bumped when the stored result format changes; part of every cell's hash."""

ARRAYS_KEY = "_arrays"
"""A result may carry numpy arrays under this key; they are stored in the cell's NPZ file."""

CellFn = Callable[[dict[str, Any]], dict[str, Any]]


class SweepError(RuntimeError):
    """A sweep could not be set up (for example Ray was requested but is not installed)."""


def _canonical(config: Mapping[str, Any]) -> str:
    return json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)


def cell_key(config: Mapping[str, Any]) -> str:
    """16 hex digits of the SHA-256 of the canonical JSON of ``config`` and the schema version."""
    payload = _canonical({"config": dict(config), "schema": SCHEMA_VERSION})
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _slug(config: Mapping[str, Any]) -> str:
    parts = [str(config[k]) for k in ("agent", "filter", "scenario", "seed") if k in config]
    text = "_".join(parts) or "cell"
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text)[:80]


def cell_paths(out_dir: Path, config: Mapping[str, Any]) -> tuple[Path, Path]:
    """Paths of a cell's JSON result and NPZ arrays (both named by a readable slug + the key)."""
    stem = f"{_slug(config)}-{cell_key(config)}"
    return out_dir / f"{stem}.json", out_dir / f"{stem}.npz"


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _jsonable(value: Any) -> Any:
    """Plain JSON types; non-finite floats become None (JSON has no NaN)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_cell(out_dir: Path, config: Mapping[str, Any], result: Mapping[str, Any]) -> Path:
    """Store a finished cell atomically; the NPZ (if any) is written before the JSON, so a JSON
    file on disk implies that its arrays are complete."""
    json_path, npz_path = cell_paths(out_dir, config)
    body = dict(result)
    arrays = body.pop(ARRAYS_KEY, None)
    if arrays:
        buf = io.BytesIO()
        np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]
        _atomic_write_bytes(npz_path, buf.getvalue())
    record = {
        "key": cell_key(config),
        "schema": SCHEMA_VERSION,
        "config": dict(config),
        "has_arrays": bool(arrays),
        "result": _jsonable(body),
    }
    _atomic_write_bytes(json_path, json.dumps(record, indent=1, allow_nan=False).encode())
    return json_path


def load_cell(
    out_dir: Path, config: Mapping[str, Any], *, need_arrays: bool = False
) -> dict[str, Any] | None:
    """The stored result of ``config``, or None if absent or not trustworthy.

    With ``need_arrays`` the NPZ must load too; its arrays are returned under :data:`ARRAYS_KEY`.
    """
    json_path, npz_path = cell_paths(out_dir, config)
    try:
        record = json.loads(json_path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("result"), dict):
        return None
    if record.get("key") != cell_key(config) or record.get("schema") != SCHEMA_VERSION:
        return None
    if _canonical(record.get("config", {})) != _canonical(config):
        return None
    result: dict[str, Any] = dict(record["result"])
    if need_arrays:
        if not record.get("has_arrays"):
            return None
        try:
            with np.load(npz_path) as npz:
                result[ARRAYS_KEY] = {k: npz[k] for k in npz.files}
        except (OSError, ValueError, EOFError, KeyError):
            return None
        except Exception:  # zipfile.BadZipFile and friends: a partial file is not trusted
            return None
    return result


def map_jobs(fn: Callable[[Any], Any], items: Sequence[Any], jobs: int = 1) -> Iterator[Any]:
    """``fn`` over ``items`` in order, in ``jobs`` worker processes when more than one (``fn``
    must then be a module-level function): the benchmarks' plain parallel map, results yielded
    as they come in order."""
    if jobs <= 1:
        yield from map(fn, items)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        yield from pool.map(fn, items)


def prune(out_dir: Path, keep: Callable[[Mapping[str, Any]], bool]) -> list[Path]:
    """Delete the stored cells of ``out_dir`` whose config ``keep`` rejects (cells of older
    code), JSON and NPZ together; returns the deleted JSON files."""
    gone = []
    for path in sorted(Path(out_dir).glob("*.json")):
        try:
            config = json.loads(path.read_text()).get("config", {})
        except (OSError, ValueError, AttributeError):
            continue  # not a cell of ours: leave it
        if not keep(config):
            path.unlink()
            path.with_suffix(".npz").unlink(missing_ok=True)
            gone.append(path)
    return gone


@dataclass
class CellOutcome:
    """What happened to one cell: ``status`` is "cached", "ok", "unavailable", "error" or
    "missing" (not stored and not computed: ``run_sweep(compute=False)``)."""

    config: dict[str, Any]
    status: str
    result: dict[str, Any] = field(default_factory=dict)
    message: str = ""
    seconds: float = 0.0
    traceback: str = ""
    """For "error": the formatted traceback of the exception the cell raised (from the worker)."""


@dataclass
class SweepSummary:
    """All cells of a sweep in their input order, and the wall time (s) of the whole sweep."""

    outcomes: list[CellOutcome]
    seconds: float

    def count(self, status: str) -> int:
        """Number of cells whose outcome has this status ("ok", "cached", "error", ...)."""
        return sum(o.status == status for o in self.outcomes)

    @property
    def computed(self) -> int:
        """Number of cells computed in this sweep (not reused from disk)."""
        return self.count("ok")

    @property
    def errors(self) -> list[CellOutcome]:
        """The cells that raised, in input order (each with its traceback)."""
        return [o for o in self.outcomes if o.status == "error"]

    def describe(self) -> str:
        """One line: how many cells ran, were reused, are unavailable or failed."""
        return (
            f"{len(self.outcomes)} cells: {self.count('ok')} computed, "
            f"{self.count('cached')} reused from disk, {self.count('unavailable')} not available, "
            f"{self.count('error')} failed"
            + (f", {self.count('missing')} not computed yet" if self.count("missing") else "")
            + f", in {self.seconds:.1f} s"
        )


class CellUnavailable(Exception):
    """Raised by a cell function when a component it needs is not importable (yet), or says
    explicitly, when it is built, that it cannot serve this cell. Never for errors while the
    cell runs: those are "error" outcomes with their traceback."""


_Guarded = tuple[str, dict[str, Any], str, float, str]


def _guarded(fn: CellFn, config: dict[str, Any]) -> _Guarded:
    """Run one cell, turning exceptions into a status so one bad cell never stops a sweep:
    (status, result, message, seconds, traceback)."""
    t0 = time.perf_counter()
    try:
        result = fn(config)
    except CellUnavailable as exc:
        return "unavailable", {}, str(exc), time.perf_counter() - t0, ""
    except Exception as exc:
        return (
            "error",
            {},
            f"{type(exc).__name__}: {exc}",
            time.perf_counter() - t0,
            traceback.format_exc(),
        )
    return "ok", result, "", time.perf_counter() - t0, ""


class _NullBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, s: str) -> None:
        pass

    def close(self) -> None:
        pass


@contextlib.contextmanager
def progress(total: int, desc: str, *, enabled: bool = True, leave: bool = True) -> Iterator[Any]:
    """A tqdm bar on stderr (a silent stand-in when tqdm is missing or ``enabled`` is False)."""
    bar: Any = _NullBar()
    if enabled:
        try:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc=desc, leave=leave, file=sys.stderr, dynamic_ncols=True)
        except ImportError:
            pass
    try:
        yield bar
    finally:
        bar.close()


def _ray_module() -> Any:
    try:
        import ray
    except ImportError:
        raise SweepError(
            "--ray needs Ray, which is not installed: pip install 'panda-ilc[sweep]' "
            "(or run without --ray: --workers K uses local processes)"
        ) from None
    return ray


def run_sweep(
    fn: CellFn,
    configs: Sequence[Mapping[str, Any]],
    out_dir: str | os.PathLike[str],
    *,
    workers: int = 1,
    use_ray: bool = False,
    ray_address: str | None = None,
    force: bool = False,
    need_arrays: bool = False,
    show_progress: bool = True,
    compute: bool = True,
    on_result: Callable[[CellOutcome], None] | None = None,
) -> SweepSummary:
    """Run every cell of ``configs`` that has no valid stored result, storing each as it ends.

    Args:
        fn: picklable ``fn(config) -> dict`` (a module-level function); may raise
            :class:`CellUnavailable` to mark the cell as not runnable here.
        configs: JSON-serialisable cell configs (duplicates are run once).
        out_dir: directory of the per-cell files.
        workers: local worker processes (1 = run in this process).
        use_ray: run on Ray instead (``ray.init(address=ray_address)``).
        force: recompute even the cells that are stored.
        need_arrays: a stored cell counts as finished only if its NPZ loads.
        show_progress: draw a progress bar.
        compute: False = only collect the stored cells; the others are reported as "missing"
            (a table of a sweep that is still running or was interrupted).
        on_result: called with each outcome as soon as it is known (cached cells first).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    ray = _ray_module() if use_ray and compute else None  # fail before any work if missing
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    unique: dict[str, dict[str, Any]] = {}
    for c in configs:
        unique.setdefault(cell_key(c), dict(c))
    outcomes: dict[str, CellOutcome] = {}
    todo: list[tuple[str, dict[str, Any]]] = []
    for key, cfg in unique.items():
        stored = None if force else load_cell(out, cfg, need_arrays=need_arrays)
        if stored is not None:
            outcomes[key] = CellOutcome(cfg, "cached", stored)
            if on_result:
                on_result(outcomes[key])
        elif not compute:
            outcomes[key] = CellOutcome(cfg, "missing", message="not computed yet")
        else:
            todo.append((key, cfg))

    def finish(
        key: str,
        cfg: dict[str, Any],
        status: str,
        res: dict[str, Any],
        msg: str,
        secs: float,
        tb: str = "",
    ) -> None:
        if status == "ok":
            write_cell(out, cfg, res)
        outcomes[key] = CellOutcome(cfg, status, res, msg, secs, tb)
        if on_result:
            on_result(outcomes[key])

    with progress(len(todo), "cells", enabled=show_progress and bool(todo)) as bar:
        if ray is not None:
            if not ray.is_initialized():
                ray.init(address=ray_address, ignore_reinit_error=True)
            remote = ray.remote(_guarded)
            pending = {remote.remote(fn, cfg): (key, cfg) for key, cfg in todo}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                key, cfg = pending.pop(done[0])
                finish(key, cfg, *ray.get(done[0]))
                bar.update()
        elif workers == 1:
            for key, cfg in todo:
                finish(key, cfg, *_guarded(fn, cfg))
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures: dict[Future[Any], tuple[str, dict[str, Any]]] = {
                    pool.submit(_guarded, fn, cfg): (key, cfg) for key, cfg in todo
                }
                remaining = set(futures)
                while remaining:
                    done_set, remaining = wait(remaining, return_when=FIRST_COMPLETED)
                    for fut in done_set:
                        key, cfg = futures[fut]
                        try:
                            finish(key, cfg, *fut.result())
                        except Exception as exc:  # a worker died (e.g. killed): report, go on
                            tb = "".join(traceback.format_exception(exc))
                            finish(key, cfg, "error", {}, f"worker failed: {exc!r}", 0.0, tb)
                        bar.update()
    ordered = [outcomes[k] for k in unique]
    return SweepSummary(ordered, time.perf_counter() - t0)

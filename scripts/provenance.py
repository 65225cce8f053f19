"""What a result file says about how it was made, and the one schema every result file has.

A *result file* is a JSON file under ``docs/benchmarks/`` (or wherever a benchmark writes) with

* ``schema`` (:data:`SCHEMA`) and ``name``: the name templates read it by (``{{name.key}}``);
* ``provenance``: command, commit, clean tree, date, machine, Python and package versions;
* ``fingerprint``: the git blob hash of every file the run exercised (the static import closure
  of the benchmark's module in ``panda_ilc_env``, ``safety_filter``, ``agents`` and
  ``scripts``, the packages' data files, and the checkpoints it loaded): ``panda-ilc report
  --stale`` compares them with the tree;
* ``summary``: the named values the templates render; ``verdicts``: each verdict with the value
  it judges, its threshold and comparator; ``tables``: Markdown tables the benchmark rendered;
* anything else the benchmark keeps (rows, settings, timings).

The compare cells are keyed by the digest of the same fingerprint (:func:`code_fingerprint`).
"""

from __future__ import annotations

import ast
import datetime as _dt
import hashlib
import json
import math
import os
import platform
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = [
    "CODE_PATHS",
    "PACKAGES",
    "SCHEMA",
    "blob_hash",
    "changed_files",
    "code_fingerprint",
    "fingerprint",
    "git_describe",
    "held_out_seed",
    "import_closure",
    "machine_description",
    "provenance",
    "script_arguments",
    "verdict",
    "write_result",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
SCHEMA = 1
"""The version of the result schema above."""
PACKAGES = ("panda_ilc_env", "safety_filter", "agents", "scripts")
"""The project's packages: the import closure stays inside them."""
_BOOKKEEPING = ("scripts.provenance", "scripts.errors", "scripts.cli")
"""Modules every benchmark imports that do not shape a number (this one, the error classes,
the command-line dispatcher): left out of the closure, so editing them stales nothing."""
CODE_PATHS = (*PACKAGES, "checkpoints", "pyproject.toml")
"""What a clean tree means for a result: no change, staged or not, tracked or not, here."""
_VERSIONED = (
    "numpy", "mujoco", "gymnasium", "proxsuite", "numba", "llvmlite", "stable-baselines3",
    "torch", "franky-control", "franky-sim",
)  # fmt: skip


def _git(*args: str, root: Path = REPO_ROOT) -> str:
    try:
        return subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, timeout=30, check=True
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


# --------------------------------------------------------------------------- fingerprint
def blob_hash(data: bytes) -> str:
    """Git's object id of a file's content (``git hash-object``), so that a fingerprint can be
    compared with ``git ls-tree`` of any commit."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _module_file(name: str, root: Path) -> Path | None:
    parts = name.split(".")
    if parts[0] not in PACKAGES:
        return None
    base = root.joinpath(*parts)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _imports(path: Path, module: str, root: Path) -> set[str]:
    """The project modules ``path`` names: its imports (lazy ones too, relative ones resolved;
    not those of an ``if __name__ == "__main__":`` block) and the module names passed as strings
    to a call (the registry's ``_attr("agents.sb3", ...)``, gymnasium's entry points)."""
    tree = ast.parse(path.read_bytes(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    skip: set[int] = set()
    for node in tree.body:
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            skip.update(id(n) for n in ast.walk(node))
    found: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)  # submodules imported by name
        elif isinstance(node, ast.Call):
            for arg in [*node.args, *(k.value for k in node.keywords)]:
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    found.add(arg.value.partition(":")[0])
    return {m for m in found if m.split(".")[0] in PACKAGES and m.replace(".", "").isidentifier()}


def import_closure(modules: Iterable[str], root: Path = REPO_ROOT) -> list[str]:
    """The files (relative POSIX paths) of ``modules`` and of every project module they import,
    directly or not, with their parent packages' ``__init__.py``: a static over-approximation
    of what a run executes (a branch not taken still counts), so no change goes unnoticed."""
    todo, seen, files = list(modules), set(), set()
    while todo:
        name = todo.pop()
        if name in seen or name in _BOOKKEEPING:
            continue
        seen.add(name)
        path = _module_file(name, root)
        if path is None:
            continue
        files.add(path.relative_to(root).as_posix())
        parts = name.split(".")
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)))
        todo.extend(_imports(path, name, root))
    return sorted(files)


def _data_files(files: Iterable[str], root: Path) -> list[str]:
    """The non-Python files of the packages in ``files`` (the MuJoCo model and its assets)."""
    out: set[str] = set()
    for pkg in sorted({f.split("/")[0] for f in files} - {"scripts"}):
        for p in (root / pkg).rglob("*"):
            if p.is_file() and p.suffix not in (".py", ".pyc") and "__pycache__" not in p.parts:
                out.add(p.relative_to(root).as_posix())
    return sorted(out)


def checkpoint_files(directory: str | os.PathLike[str], root: Path = REPO_ROOT) -> list[str]:
    """The files that define a checkpoint (model, normalisation, config; not its logs)."""
    d = Path(directory)
    d = d if d.is_absolute() else root / d
    names = ("model.zip", "vecnormalize.pkl", "config.json")
    return [str(p) for p in (d / n for n in names) if p.is_file()]


def fingerprint(
    modules: Sequence[str], data: Iterable[str | os.PathLike[str]] = (), root: Path = REPO_ROOT
) -> dict[str, Any]:
    """``{"digest": 12 hex digits, "files": {path: git blob hash}}`` of the import closure of
    ``modules``, the packages' data files and the extra ``data`` files (checkpoints)."""
    files = import_closure(modules, root)
    paths = files + _data_files(files, root)
    for p in data:
        q = (root / p).resolve()  # root / an absolute path is that path
        paths.append(q.relative_to(root).as_posix() if q.is_relative_to(root) else str(q))
    table = {p: blob_hash((root / p).read_bytes()) for p in sorted(set(paths))}
    digest = hashlib.sha256(json.dumps(table, sort_keys=True).encode()).hexdigest()[:12]
    return {"digest": digest, "files": table}


def changed_files(recorded: Mapping[str, str], root: Path = REPO_ROOT) -> list[str]:
    """The files of a recorded fingerprint whose content differs in the tree under ``root``
    (or that are gone)."""
    out = []
    for rel, blob in recorded.items():
        path = root / rel
        if not path.is_file() or blob_hash(path.read_bytes()) != blob:
            out.append(rel)
    return out


def code_fingerprint() -> str:
    """The digest that keys the stored compare cells: the closure of the cell runner
    (:mod:`scripts.cell`, which reaches every agent and filter through the registry) and every
    shipped checkpoint (the registry's RL agents)."""
    ckpt = REPO_ROOT / "checkpoints"
    data = [f for d in sorted(ckpt.iterdir()) if d.is_dir() for f in checkpoint_files(d)]
    return str(fingerprint(["scripts.cell"], data)["digest"])


# --------------------------------------------------------------------------- provenance
def git_describe() -> str:
    """Short commit of the working tree, with "+dirty" when the code has uncommitted changes
    ("unknown" outside a git checkout)."""
    head = _git("rev-parse", "--short", "HEAD")
    if not head:
        return "unknown"
    return head + ("" if _clean() else "+dirty")


def _clean(root: Path = REPO_ROOT) -> bool:
    """No change in :data:`CODE_PATHS`: modified, staged or untracked (a new module counts)."""
    return not _git("status", "--porcelain", "--untracked-files=all", "--", *CODE_PATHS, root=root)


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
    """How a result is being made, taken when the run starts (it rewrites its own files)."""
    versions: dict[str, str | None] = {}
    for name in _VERSIONED:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "command": " ".join(command),
        "commit": _git("rev-parse", "HEAD") or "unknown",
        "clean_tree": _clean(),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_description(),
        "python": platform.python_version(),
        "versions": versions,
    }


def held_out_seed(prov: Mapping[str, Any]) -> int:
    """The held-out seed of a run: the first 8 hex digits of its commit (``prov`` from
    :func:`provenance`), so it is fixed only once the code is committed and cannot have been
    looked at while the code was written; the development seed is the one the code was tuned
    on. A run from a dirty tree gets one too, but its result file is refused by the report."""
    commit = str(prov.get("commit") or "")
    try:
        return int(commit[:8], 16)
    except ValueError:
        raise ValueError(f"no commit to derive a held-out seed from: {commit!r}") from None


# --------------------------------------------------------------------------- result files
def verdict(
    holds: bool,
    rule: str,
    value: Any,
    threshold: Any,
    comparator: str | None = None,
    *,
    measurable: bool = True,
) -> dict[str, Any]:
    """One verdict as a result file records it: "holds", "fails" or (when ``measurable`` is
    False, e.g. a recovery from a bound that was never kept) "not measurable", with the rule,
    the value judged, the threshold it was judged against and the comparator it came from."""
    word = ("holds" if holds else "fails") if measurable else "not measurable"
    return {
        "verdict": word,
        "rule": rule,
        "value": value,
        "threshold": threshold,
        "comparator": comparator,
    }


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, str | bytes):  # numpy scalars
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_result(
    path: str | os.PathLike[str],
    name: str,
    *,
    prov: Mapping[str, Any],
    module: str,
    summary: Mapping[str, Any],
    verdicts: Mapping[str, Any] | None = None,
    tables: Mapping[str, str] | None = None,
    data: Iterable[str | os.PathLike[str]] = (),
    upstream: Iterable[Mapping[str, str]] = (),
    **extra: Any,
) -> dict[str, Any]:
    """Write a result file of :data:`SCHEMA` (the module docstring) and return it: ``prov``
    from :func:`provenance` at the start of the run, ``module`` the benchmark's module
    (``"scripts.ablation"``), ``data`` the checkpoints or other files it loaded, ``upstream`` the
    fingerprint file tables of the runs it was computed from (they join its own), ``extra`` what
    else the file keeps. Non-finite floats become null."""
    fp = fingerprint([module], data)
    upstream = list(upstream)
    for table in upstream:
        for rel, blob in table.items():
            # inputs run on different versions of a file: no tree matches them all
            fp["files"][rel] = blob if fp["files"].get(rel, blob) == blob else "mixed"
    if upstream:
        fp["digest"] = hashlib.sha256(json.dumps(fp["files"], sort_keys=True).encode()).hexdigest()[
            :12
        ]
    doc = {
        "schema": SCHEMA,
        "name": name,
        "provenance": dict(prov),
        "fingerprint": fp,
        "summary": summary,
        "verdicts": dict(verdicts or {}),
        "tables": dict(tables or {}),
        **extra,
    }
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(_jsonable(doc), indent=1, ensure_ascii=False) + "\n")
    return doc

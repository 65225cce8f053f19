"""``panda-ilc report``: render the README's results section from the committed result files.

    panda-ilc report                  # rewrite README.md between the results markers
    panda-ilc report --check          # exit 1 if README.md differs from what the files say
    panda-ilc report --allow-dirty    # accept result files made from a dirty tree

Every number of the section is a *fact* (:mod:`scripts.report_facts`): a name bound to one
committed result file, a selector into it (a JSON path, or CSV rows filtered by column values
and one column), an aggregation and a format. The template (``docs/templates/results.md``) is
Markdown with ``{{fact}}`` placeholders, ``{{table:NAME}}`` blocks (tables rendered by the
project's own table code from a CSV) and ``{{source:NAME}}`` lines (the command, the file and
its provenance). Nothing is computed: the renderer only reads the files, so after a benchmark
is re-run ``panda-ilc report`` brings the README up to date.

Result files whose provenance says ``clean_tree: false`` (or a commit ending in ``+dirty``) are
refused unless ``--allow-dirty``; files without a command, commit, clean-tree flag, machine or
versions are listed on stderr.
"""

from __future__ import annotations

import argparse
import csv
import difflib
import json
import math
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scripts.errors import DirtyResultError, ReportError

__all__ = [
    "MARK_END",
    "MARK_START",
    "Fact",
    "Mismatch",
    "Provenance",
    "Rendered",
    "Source",
    "Table",
    "add_arguments",
    "check",
    "main",
    "read_provenance",
    "render",
    "select",
    "write",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
MARK_START = "<!-- results:start -->"
MARK_END = "<!-- results:end -->"
PROVENANCE_KEYS = ("command", "commit", "clean_tree", "machine", "versions")
_PLACEHOLDER = re.compile(r"\{\{\s*([^{}]+?)\s*\}\}")
_NUMBER = re.compile(r"[-+−]?\d[\d,]*(?:\.\d+)?(?:[eE][-+]?\d+)?")

Step = str | int | Mapping[str, Any]
"""One step of a selector: a key (or, on a list of rows, a column), an index, or a filter
``{column: value}`` keeping the rows whose columns equal the values."""


@dataclass(frozen=True)
class Source:
    """A committed result file; ``provenance`` is the JSON file that says how it was made (the
    file itself when omitted). ``command`` overrides nothing: it is only read from the file."""

    name: str
    path: str
    provenance: str | None = None
    commits: tuple[str, tuple[str, ...]] | None = None
    """(glob, JSON path): per-cell files whose recorded commits (``+dirty`` marks a dirty
    tree) are added to the provenance, for runs that keep their commit in each cell."""


@dataclass(frozen=True)
class Fact:
    """One number of the README: ``agg`` of ``select(path)`` in ``source``, times ``scale``,
    formatted by ``fmt``."""

    name: str
    source: str
    path: tuple[Step, ...]
    fmt: Callable[[Any], str]
    agg: str = "one"
    scale: float = 1.0


@dataclass(frozen=True)
class Table:
    """A table block: ``render(data)`` turns the source's rows into Markdown."""

    name: str
    source: str
    render: Callable[[Any], str]


@dataclass(frozen=True)
class Provenance:
    """What a result file says about how it was made; ``missing`` lists the absent keys."""

    file: str
    command: str | None
    commit: str | None
    clean_tree: bool | None
    machine: str | None
    versions: Mapping[str, Any] | None
    missing: tuple[str, ...]


@dataclass
class Rendered:
    """A rendered section: the text, where each fact landed, and the files it read."""

    text: str
    facts: list[tuple[int, str, str, str]] = field(default_factory=list)
    """(line number in ``text``, fact name, value, source file) for every placeholder."""
    sources: dict[str, Provenance] = field(default_factory=dict)


@dataclass(frozen=True)
class Mismatch:
    """A line of the README's section that differs from the rendering."""

    line: int
    expected: str
    found: str
    facts: tuple[tuple[str, str, str, str], ...]
    """(fact name, value from the file, value found in the README, file) on that line."""

    def describe(self, readme: str) -> str:
        """One message per differing fact, or the whole line when no fact differs."""
        if self.facts:
            return "\n".join(
                f"{readme}: results line {self.line}: fact '{name}' is {value} in {file} "
                f"but the README says {found}"
                for name, value, found, file in self.facts
            )
        return (
            f"{readme}: results line {self.line} differs from the template:\n"
            f"  expected: {self.expected}\n  found:    {self.found}"
        )


# --------------------------------------------------------------------------- reading files
def _cell(value: str) -> Any:
    if value == "":
        return None
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return value


def load(path: Path) -> Any:
    """A JSON file as parsed, a CSV file as a list of rows (numbers converted)."""
    if not path.is_file():
        raise ReportError(f"result file not found: {path}")
    if path.suffix == ".csv":
        with path.open(newline="") as fh:
            return [{k: _cell(v) for k, v in row.items()} for row in csv.DictReader(fh)]
    if path.suffix == ".json":
        return json.loads(path.read_text())
    raise ReportError(f"{path}: only .json and .csv result files can back a figure")


def _matches(row: Any, where: Mapping[str, Any]) -> bool:
    if not isinstance(row, Mapping):
        return False
    for key, want in where.items():
        have = row.get(key)
        if isinstance(want, float | int) and isinstance(have, float | int):
            if float(have) != float(want):
                return False
        elif have != want:
            return False
    return True


def select(data: Any, path: Sequence[Step], where: str = "") -> Any:
    """Follow ``path`` into ``data``; on a list, a string step maps over the rows and a mapping
    step keeps the matching rows. Raises :class:`ReportError` naming ``where`` on a miss."""
    for step in path:
        if isinstance(step, Mapping):
            if not isinstance(data, list):
                raise ReportError(f"{where}: filter {dict(step)} applied to a non-list")
            data = [r for r in data if _matches(r, step)]
        elif isinstance(data, list) and isinstance(step, str):
            try:
                data = [r[step] for r in data]
            except (KeyError, TypeError) as exc:
                raise ReportError(f"{where}: rows have no column {step!r}") from exc
        else:
            try:
                data = data[step]
            except (KeyError, IndexError, TypeError) as exc:
                raise ReportError(f"{where}: no {step!r} at this point of the path") from exc
    return data


def _aggregate(values: Any, agg: str, where: str) -> Any:
    if agg == "raw":
        return values
    vals = values if isinstance(values, list) else [values]
    if agg == "count":
        return len(vals)
    if not vals:
        raise ReportError(f"{where}: the selector matches nothing")
    if agg == "one":
        if len(vals) != 1:
            raise ReportError(f"{where}: the selector matches {len(vals)} values, not one")
        return vals[0]
    nums = [float(v) for v in vals if v is not None]
    ops: dict[str, Callable[[], Any]] = {
        "first": lambda: vals[0],
        "last": lambda: vals[-1],
        "min": lambda: min(nums),
        "max": lambda: max(nums),
        "sum": lambda: sum(nums),
        "mean": lambda: sum(nums) / len(nums),
        "range": lambda: (min(nums), max(nums)),
        "list": lambda: list(vals),
        "positive": lambda: sum(1 for v in nums if v > 0),
        # rises of more than 2 % from one iteration to the next, from iteration 5 on
        "rises": lambda: sum(1 for i in range(5, len(nums)) if nums[i] > 1.02 * nums[i - 1]),
    }
    if agg not in ops:
        raise ReportError(f"{where}: unknown aggregation {agg!r}")
    return ops[agg]()


def read_provenance(root: Path, source: Source) -> Provenance:
    """The provenance of ``source`` (from its own JSON or its ``provenance`` file)."""
    rel = source.provenance or source.path
    path = root / rel
    meta: Any = load(path) if path.suffix == ".json" else {}
    if not isinstance(meta, Mapping):
        meta = {}
    command = meta.get("command")
    commit = meta.get("commit") or meta.get("git_commit") or meta.get("code")
    if source.commits is not None:
        pattern, key = source.commits
        recorded = sorted({str(select(load(f), key, str(f))) for f in sorted(root.glob(pattern))})
        if recorded:
            commit = ", ".join(recorded)
    clean = meta.get("clean_tree", meta.get("tree_clean"))
    if clean is None and isinstance(commit, str) and commit:
        clean = "+dirty" not in commit
    found = {
        "command": command,
        "commit": commit,
        "clean_tree": meta.get("clean_tree", meta.get("tree_clean")),
        "machine": meta.get("machine"),
        "versions": meta.get("versions"),
    }
    errors = meta.get("errors")
    if errors:
        raise ReportError(f"{rel}: the run recorded {len(errors)} failed cell(s); not rendered")
    return Provenance(
        file=rel,
        command=command,
        commit=commit,
        clean_tree=None if clean is None else bool(clean),
        machine=meta.get("machine"),
        versions=meta.get("versions"),
        missing=tuple(k for k in PROVENANCE_KEYS if found[k] in (None, "", {})),
    )


def _source_line(source: Source, prov: Provenance) -> str:
    parts = [f"result file `{source.path}`"]
    if source.provenance:
        parts.append(f"provenance `{source.provenance}`")
    if prov.commit:
        short = ", ".join(c.strip()[:7] + ("+dirty" if "+dirty" in c else "")
                          for c in str(prov.commit).split(","))  # fmt: skip
        parts.append(f"code {short}")
    else:
        parts.append("commit not recorded")
    if prov.clean_tree is False:
        parts.append("**uncommitted changes in the tree**")
    elif prov.clean_tree is None:
        parts.append("clean tree not recorded")
    if prov.machine:
        parts.append(prov.machine)
    if prov.versions:
        shown = [f"{k} {v}" for k, v in prov.versions.items() if k in ("numpy", "gymnasium") and v]
        parts.extend(shown)
    command = f"Produced by `{prov.command.strip()}`" if prov.command else "Command not recorded"
    return f"{command}; " + ", ".join(parts) + "."


# --------------------------------------------------------------------------- rendering
def render(
    template: str,
    *,
    root: Path = REPO_ROOT,
    sources: Mapping[str, Source] | None = None,
    facts: Mapping[str, Fact] | None = None,
    tables: Mapping[str, Table] | None = None,
    allow_dirty: bool = False,
) -> Rendered:
    """Fill ``template`` from the result files under ``root``; refuses dirty files unless
    ``allow_dirty`` (:class:`DirtyResultError` lists them)."""
    from scripts import report_facts

    sources = report_facts.SOURCES if sources is None else sources
    facts = report_facts.FACTS if facts is None else facts
    tables = report_facts.TABLES if tables is None else tables
    cache: dict[str, Any] = {}
    out = Rendered(text="")

    def source(name: str) -> tuple[Source, Any]:
        if name not in sources:
            raise ReportError(f"unknown result source {name!r}")
        src = sources[name]
        if name not in cache:
            cache[name] = load(root / src.path)
            out.sources[name] = read_provenance(root, src)
        return src, cache[name]

    pieces: list[str] = []
    pending: list[tuple[int, str, str, str]] = []
    pos = 0
    for m in _PLACEHOLDER.finditer(template):
        pieces.append(template[pos : m.start()])
        key = m.group(1)
        kind, _, name = key.partition(":") if ":" in key else ("fact", "", key)
        if kind == "fact":
            if name not in facts:
                raise ReportError(f"template: unknown fact {{{{{name}}}}}")
            fact = facts[name]
            src, data = source(fact.source)
            where = f"fact {name!r} ({src.path})"
            value = _aggregate(select(data, fact.path, where), fact.agg, where)
            text = _format(fact, value, where)
            line = "".join(pieces).count("\n") + 1
            pending.append((line, name, text, src.path))
        elif kind == "table":
            if name not in tables:
                raise ReportError(f"template: unknown table {{{{table:{name}}}}}")
            src, data = source(tables[name].source)
            text = (
                tables[name].render(data).strip()
                + "\n\n"
                + _source_line(src, out.sources[tables[name].source])
            )
        elif kind == "source":
            src, _ = source(name)
            text = _source_line(src, out.sources[name])
        else:
            raise ReportError(f"template: unknown placeholder kind {kind!r} in {{{{{key}}}}}")
        pieces.append(text)
        pos = m.end()
    pieces.append(template[pos:])
    out.text = "".join(pieces)
    out.facts = pending
    dirty = sorted({p.file for p in out.sources.values() if p.clean_tree is False})
    if dirty and not allow_dirty:
        raise DirtyResultError(dirty)
    return out


def _format(fact: Fact, value: Any, where: str) -> str:
    try:
        if isinstance(value, tuple):
            lo, hi = (fact.fmt(v * fact.scale) for v in value)
            return lo if lo == hi else f"{lo}–{hi}"
        if isinstance(value, list) and fact.agg != "raw":  # "raw": the selection to the format
            return ", ".join(fact.fmt(v * fact.scale) for v in value)
        if isinstance(value, int | float) and not isinstance(value, bool):
            if isinstance(value, float) and math.isnan(value):
                raise ReportError(f"{where}: the value is NaN")
            return fact.fmt(value * fact.scale if fact.scale != 1.0 else value)
        return fact.fmt(value)
    except (TypeError, ValueError) as exc:
        raise ReportError(f"{where}: cannot format {value!r}: {exc}") from exc


# --------------------------------------------------------------------------- README
def _split(text: str, readme: str) -> tuple[str, str, str]:
    start, end = text.find(MARK_START), text.find(MARK_END)
    if start < 0 or end < start or text.count(MARK_START) != 1 or text.count(MARK_END) != 1:
        raise ReportError(f"{readme}: needs exactly one '{MARK_START}' ... '{MARK_END}' region")
    head = text[: start + len(MARK_START)]
    return head, text[len(head) : end], text[end:]


def _body(rendered: Rendered) -> str:
    return "\n" + rendered.text.strip("\n") + "\n\n"


def _template(root: Path) -> str:
    path = root / "docs" / "templates" / "results.md"
    if not path.is_file():
        raise ReportError(f"template not found: {path}")
    return path.read_text()


def write(root: Path = REPO_ROOT, *, allow_dirty: bool = False) -> Rendered:
    """Rewrite ``README.md`` under ``root`` between the results markers."""
    readme = root / "README.md"
    head, _, tail = _split(readme.read_text(), str(readme))
    rendered = render(_template(root), root=root, allow_dirty=allow_dirty)
    readme.write_text(head + _body(rendered) + tail)
    return rendered


def check(root: Path = REPO_ROOT, *, allow_dirty: bool = False) -> tuple[list[Mismatch], Rendered]:
    """The lines of README.md's results section that differ from a fresh rendering (and the
    rendering itself)."""
    readme = root / "README.md"
    _, current, _ = _split(readme.read_text(), str(readme))
    rendered = render(_template(root), root=root, allow_dirty=allow_dirty)
    want = _body(rendered).split("\n")
    have = current.split("\n")
    lead = len(rendered.text) - len(rendered.text.lstrip("\n"))
    by_line: dict[int, list[tuple[str, str, str]]] = {}
    for line, name, value, file in rendered.facts:
        by_line.setdefault(line - lead, []).append((name, value, file))  # index into want
    out: list[Mismatch] = []
    offset = _first_line(root)
    matcher = difflib.SequenceMatcher(a=want, b=have, autojunk=False)
    for tag, a0, a1, b0, b1 in matcher.get_opcodes():
        if tag == "equal":
            continue
        for k in range(max(a1 - a0, b1 - b0)):
            i, j = a0 + k, b0 + k
            expected = want[i] if i < a1 else ""
            found = have[j] if j < b1 else ""
            facts = [
                (name, value, _differing(expected, found), file)
                for name, value, file in (by_line.get(i, []) if i < a1 else [])
                if not _contains(found, value)
            ]
            out.append(Mismatch(offset + min(j, b1), expected, found, tuple(facts)))
    return out, rendered


def _first_line(root: Path) -> int:
    """Line number (1-based) of the results start marker in README.md."""
    text = (root / "README.md").read_text()
    return text[: text.find(MARK_START)].count("\n") + 1


def _contains(line: str, value: str) -> bool:
    """Whether ``value`` stands in ``line`` as a whole number/word (not inside a longer one)."""
    return re.search(r"(?<![\w.])" + re.escape(value) + r"(?![\w.]*\d)", line) is not None


def _differing(expected: str, found: str) -> str:
    """The numbers of ``found`` that ``expected`` does not have (what was edited)."""
    want = set(_NUMBER.findall(expected))
    extra = [n for n in _NUMBER.findall(found) if n not in want]
    return ", ".join(extra) if extra else repr(found.strip())


# --------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``panda-ilc report``."""
    p.add_argument("--check", action="store_true", help="exit 1 when README.md is out of date")
    p.add_argument(
        "--allow-dirty", action="store_true", help="accept result files made from a dirty tree"
    )
    p.add_argument("--root", type=Path, default=REPO_ROOT, help=argparse.SUPPRESS)


def _warn_missing(rendered_sources: Mapping[str, Provenance]) -> None:
    for prov in sorted(rendered_sources.values(), key=lambda p: p.file):
        if prov.missing:
            print(
                f"panda-ilc report: {prov.file} lacks provenance: {', '.join(prov.missing)}",
                file=sys.stderr,
            )
    dirty = sorted({p.file for p in rendered_sources.values() if p.clean_tree is False})
    for f in dirty:
        print(f"panda-ilc report: accepted with --allow-dirty: {f}", file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    """Rewrite README.md's results section, or with ``--check`` compare it; 1 on a difference."""
    root: Path = args.root
    if args.check:
        mismatches, rendered = check(root, allow_dirty=args.allow_dirty)
        _warn_missing(rendered.sources)
        if mismatches:
            for m in mismatches:
                print(m.describe("README.md"), file=sys.stderr)
            print(
                f"panda-ilc report --check: {len(mismatches)} line(s) of README.md's results "
                "section differ from the result files; run `panda-ilc report`",
                file=sys.stderr,
            )
            return 1
        print("README.md's results section matches the committed result files")
        return 0
    rendered = write(root, allow_dirty=args.allow_dirty)
    _warn_missing(rendered.sources)
    print(f"rewrote {root / 'README.md'}: {len(rendered.facts)} facts from "
          f"{len(rendered.sources)} result files")  # fmt: skip
    return 0

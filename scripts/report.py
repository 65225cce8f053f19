"""``panda-ilc report``: render the README's results section and the blocks of docs/ from the
committed result files.

    panda-ilc report                  # rewrite every block of README.md and docs/
    panda-ilc report --check          # exit 1 if a block differs from what the files say
    panda-ilc report --allow-dirty    # accept result files made from a dirty tree

A *block* is a region of a Markdown page rendered from a template: README.md's results section
(between ``<!-- results:start -->`` and ``<!-- results:end -->``, template
``docs/templates/results.md``) and, in README.md or any page of docs/, a region between
``<!-- report:begin NAME -->`` and ``<!-- report:end NAME -->`` (template
``docs/templates/NAME.md``). One renderer fills them all.

Every number of a block is a *fact* (:mod:`scripts.report_facts`): a name bound to one
committed result file, a selector into it (a JSON path, or CSV rows filtered by column values
and one column), an aggregation and a format. The template (``docs/templates/results.md``) is
Markdown with ``{{fact}}`` placeholders, ``{{table:NAME}}`` blocks (tables rendered by the
project's own table code from a CSV) and ``{{source:NAME}}`` lines (the command, the file and
its provenance). Nothing is computed: the renderer only reads the files, so after a benchmark
is re-run ``panda-ilc report`` brings the README and docs/ up to date.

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
    "Block",
    "Fact",
    "Mismatch",
    "Provenance",
    "Rendered",
    "Source",
    "Table",
    "add_arguments",
    "blocks",
    "check",
    "main",
    "pages",
    "read_provenance",
    "render",
    "select",
    "templates",
    "write",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
MARK_START = "<!-- results:start -->"
MARK_END = "<!-- results:end -->"
PROVENANCE_KEYS = ("command", "commit", "clean_tree", "machine", "versions")
_BEGIN = re.compile(r"^<!-- report:begin ([\w.-]+) -->[ \t]*$", re.M)  # a line of its own
_END = re.compile(r"^<!-- report:end ([\w.-]+) -->[ \t]*$", re.M)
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
    """A line of a rendered block that differs from the rendering."""

    line: int
    expected: str
    found: str
    facts: tuple[tuple[str, str, str, str], ...]
    """(fact name, value from the file, value found in the page, file) on that line."""
    file: str = "README.md"
    block: str = "results"

    def describe(self) -> str:
        """One message per differing fact, or the whole line when no fact differs."""
        where = f"{self.file}: block '{self.block}' line {self.line}"
        says = "the README says" if self.file == "README.md" else f"{self.file} says"
        if self.facts:
            return "\n".join(
                f"{where}: fact '{name}' is {value} in {file} but {says} {found}"
                for name, value, found, file in self.facts
            )
        return (
            f"{where} differs from docs/templates/{self.block}.md:\n"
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
        if isinstance(want, tuple):  # any of these (a name and its former spellings)
            if have not in want:
                return False
        elif isinstance(want, float | int) and isinstance(have, float | int):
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


# --------------------------------------------------------------------------- blocks
@dataclass(frozen=True)
class Block:
    """A rendered region of a Markdown page: the text between the end of its begin marker
    (``start``) and its end marker (``end``), filled from ``docs/templates/NAME.md``."""

    file: str
    name: str
    start: int
    end: int
    line: int
    """Line number (1-based) of the begin marker in ``file``."""


def pages(root: Path) -> list[Path]:
    """The Markdown pages that may hold blocks: README.md and docs/ (templates and the result
    files' own READMEs under docs/benchmarks/ excepted)."""
    skip = (root / "docs" / "templates", root / "docs" / "benchmarks")
    docs = sorted(p for p in (root / "docs").rglob("*.md") if not any(d in p.parents for d in skip))
    return [p for p in [root / "README.md", *docs] if p.is_file()]


def templates(root: Path) -> dict[str, Path]:
    """Block name -> template file (``docs/templates/NAME.md``)."""
    return {p.stem: p for p in sorted((root / "docs" / "templates").glob("*.md"))}


def blocks(text: str, file: str) -> list[Block]:
    """The blocks of one page, in order. README.md's results section (``MARK_START`` ...
    ``MARK_END``, exactly one) is the block ``results``; any page may hold
    ``<!-- report:begin NAME -->`` ... ``<!-- report:end NAME -->`` blocks, each marker on a
    line of its own (a marker quoted inside a line is text), not nested."""
    found: list[Block] = []
    if file == "README.md":
        start, end = text.find(MARK_START), text.find(MARK_END)
        if start < 0 or end < start or text.count(MARK_START) != 1 or text.count(MARK_END) != 1:
            raise ReportError(f"{file}: needs exactly one '{MARK_START}' ... '{MARK_END}' region")
        line = text[:start].count("\n") + 1
        found.append(Block(file, "results", start + len(MARK_START), end, line))
    marks = sorted([(m.start(), "begin", m) for m in _BEGIN.finditer(text)]
                   + [(m.start(), "end", m) for m in _END.finditer(text)])  # fmt: skip
    open_: re.Match[str] | None = None
    for _, kind, m in marks:
        line = text[: m.start()].count("\n") + 1
        if kind == "begin":
            if open_ is not None:
                raise ReportError(
                    f"{file}:{line}: block '{m.group(1)}' begins inside block '{open_.group(1)}'"
                )
            open_ = m
        elif open_ is None or open_.group(1) != m.group(1):
            raise ReportError(f"{file}:{line}: '{m.group(0)}' without its begin marker")
        else:
            found.append(Block(file, m.group(1), open_.end(), m.start(),
                               text[: open_.start()].count("\n") + 1))  # fmt: skip
            open_ = None
    if open_ is not None:
        line = text[: open_.start()].count("\n") + 1
        raise ReportError(f"{file}:{line}: block '{open_.group(1)}' has no end marker")
    return sorted(found, key=lambda b: b.start)


def _body(rendered: Rendered) -> str:
    return "\n" + rendered.text.strip("\n") + "\n\n"


def _render_block(root: Path, block: Block, allow_dirty: bool) -> Rendered:
    known = templates(root)
    if block.name not in known:
        raise ReportError(
            f"{block.file}:{block.line}: unknown block '{block.name}'; the templates in "
            f"docs/templates/ are: {', '.join(sorted(known)) or 'none'}"
        )
    return render(known[block.name].read_text(), root=root, allow_dirty=allow_dirty)


def _merge(parts: Sequence[Rendered]) -> Rendered:
    out = Rendered(text="")
    for r in parts:
        out.facts.extend(r.facts)
        out.sources.update(r.sources)
    return out


def _all_blocks(root: Path) -> list[tuple[Path, str, list[Block]]]:
    found = []
    for page in pages(root):
        rel = page.relative_to(root).as_posix()
        text = page.read_text()
        found.append((page, text, blocks(text, rel)))
    return found


def write(root: Path = REPO_ROOT, *, allow_dirty: bool = False) -> Rendered:
    """Rewrite every block of README.md and docs/ under ``root`` from its template; returns
    the facts and sources of all blocks together."""
    parts: list[Rendered] = []
    for page, text, found in _all_blocks(root):
        pieces, pos = [], 0
        for block in found:
            rendered = _render_block(root, block, allow_dirty)
            parts.append(rendered)
            pieces += [text[pos : block.start], _body(rendered)]
            pos = block.end
        if found:
            page.write_text("".join(pieces) + text[pos:])
    return _merge(parts)


def check(root: Path = REPO_ROOT, *, allow_dirty: bool = False) -> tuple[list[Mismatch], Rendered]:
    """The lines of every block of README.md and docs/ that differ from a fresh rendering (and
    the renderings, merged)."""
    out: list[Mismatch] = []
    parts: list[Rendered] = []
    for _, text, found in _all_blocks(root):
        for block in found:
            rendered = _render_block(root, block, allow_dirty)
            parts.append(rendered)
            out.extend(_compare(block, text[block.start : block.end], rendered))
    return out, _merge(parts)


def _compare(block: Block, current: str, rendered: Rendered) -> list[Mismatch]:
    want = _body(rendered).split("\n")
    have = current.split("\n")
    lead = len(rendered.text) - len(rendered.text.lstrip("\n"))
    by_line: dict[int, list[tuple[str, str, str]]] = {}
    for line, name, value, file in rendered.facts:
        by_line.setdefault(line - lead, []).append((name, value, file))  # index into want
    out: list[Mismatch] = []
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
            out.append(Mismatch(block.line + min(j, b1), expected, found, tuple(facts),
                                block.file, block.name))  # fmt: skip
    return out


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
    p.add_argument(
        "--check", action="store_true", help="exit 1 when a block of README.md or docs/ is stale"
    )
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
    """Rewrite every block of README.md and docs/, or with ``--check`` compare them; 1 on a
    difference."""
    root: Path = args.root
    if args.check:
        mismatches, rendered = check(root, allow_dirty=args.allow_dirty)
        _warn_missing(rendered.sources)
        if mismatches:
            for m in mismatches:
                print(m.describe(), file=sys.stderr)
            files = sorted({m.file for m in mismatches})
            print(
                f"panda-ilc report --check: {len(mismatches)} line(s) of the rendered blocks of "
                f"{', '.join(files)} differ from the result files; run `panda-ilc report`",
                file=sys.stderr,
            )
            return 1
        print("the rendered blocks of README.md and docs/ match the committed result files")
        return 0
    rendered = write(root, allow_dirty=args.allow_dirty)
    _warn_missing(rendered.sources)
    print(f"rewrote the blocks of README.md and docs/ under {root}: {len(rendered.facts)} facts "
          f"from {len(rendered.sources)} result files")  # fmt: skip
    return 0

"""``panda-ilc report``: render the blocks of README.md and docs/ from the committed result files.

    panda-ilc report                  # rewrite every block of README.md and docs/
    panda-ilc report --check          # exit 1 if a block differs from what the files say
    panda-ilc report --stale          # list the result files whose code changed; exit 1 if any
    panda-ilc report --allow-dirty    # accept result files made from a dirty tree

A *block* is a region of a Markdown page rendered from a template: README.md's results section
(between ``<!-- results:start -->`` and ``<!-- results:end -->``, template
``docs/templates/headline.md``) and, in any page, a region between ``<!-- report:begin NAME -->``
and ``<!-- report:end NAME -->`` (template ``docs/templates/NAME.md``).

A template reads the result files (:mod:`scripts.provenance`: one schema) by name:
``{{NAME.key}}`` or ``{{NAME.key:FORMAT}}`` is a value of the summary or a verdict of the file
named NAME (``FORMAT``: ``sciN``, ``sigN``, ``fixN``, ``pctN`` for a fraction, ``int``),
``{{table:NAME.key}}`` a table the benchmark rendered, ``{{source:NAME}}`` the file's command
and provenance. The benchmarks compute every value and verdict; this module only reads and
formats. ``--check`` also fails when a summary value or table of a result file is rendered
nowhere. A value read from a file whose code has changed since it was run (``--stale``) is
marked †, and so is its table and source line.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scripts.errors import DirtyResultError, ReportError
from scripts.provenance import SCHEMA, changed_files

__all__ = [
    "MARK_END",
    "MARK_START",
    "STALE_MARK",
    "Block",
    "Mismatch",
    "Rendered",
    "Result",
    "add_arguments",
    "blocks",
    "check",
    "format_value",
    "main",
    "pages",
    "render",
    "results",
    "stale",
    "templates",
    "write",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = "docs/benchmarks"
MARK_START = "<!-- results:start -->"
MARK_END = "<!-- results:end -->"
README_BLOCK = "headline"
"""The template of README.md's results section."""
STALE_MARK = "†"
_BEGIN = re.compile(r"^<!-- report:begin ([\w.-]+) -->[ \t]*$", re.M)  # a line of its own
_END = re.compile(r"^<!-- report:end ([\w.-]+) -->[ \t]*$", re.M)
_PLACEHOLDER = re.compile(r"\{\{\s*([^{}]+?)\s*\}\}")
_NUMBER = re.compile(r"[-+−]?\d[\d,]*(?:\.\d+)?(?:[eE][-+]?\d+)?")
_FORMAT = re.compile(r"(sci|sig|fix|pct)(\d)|int")


# --------------------------------------------------------------------------- result files
@dataclass
class Result:
    """One result file: its name, path (relative to the root), content, the named values of
    its summary and verdicts, and the files of its fingerprint that changed since it was run
    (None: historical, kept as a record of older code and not checked)."""

    name: str
    path: str
    doc: Mapping[str, Any]
    values: dict[str, Any]
    changed: list[str] | None

    @property
    def stale(self) -> bool:
        """Whether the code this file exercised has changed since (historical files are not)."""
        return bool(self.changed)


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def results(root: Path = REPO_ROOT) -> dict[str, Result]:
    """Every result file of the schema under ``docs/benchmarks`` (stored compare cells aside),
    by name; two files of one name are an error."""
    found: dict[str, Result] = {}
    for path in sorted((root / RESULTS_DIR).rglob("*.json")):
        if "cells" in path.parts:
            continue
        try:
            doc = json.loads(path.read_text())
        except ValueError as exc:
            raise ReportError(f"{path}: not JSON: {exc}") from exc
        if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
            continue
        rel = path.relative_to(root).as_posix()
        name = str(doc["name"])
        if name in found:
            raise ReportError(f"two result files are named {name!r}: {found[name].path}, {rel}")
        values = _flatten(doc.get("summary") or {})
        for vname, rec in (doc.get("verdicts") or {}).items():
            if vname in values:
                raise ReportError(f"{rel}: {vname!r} is both a summary value and a verdict")
            values[vname] = rec["verdict"]
            values.update({f"{vname}.{k}": v for k, v in rec.items() if k != "verdict"})
        changed = (
            None if doc.get("historical") else changed_files(doc["fingerprint"]["files"], root)
        )
        found[name] = Result(name, rel, doc, values, changed)
    return found


def stale(root: Path = REPO_ROOT) -> list[Result]:
    """The result files whose fingerprint no longer matches the tree."""
    return [r for r in results(root).values() if r.stale]


# --------------------------------------------------------------------------- formatting
def format_value(value: Any, fmt: str | None = None) -> str:
    """``value`` as the template asks: ``sciN`` (``2.4e-4``), ``sigN`` significant digits,
    ``fixN`` decimals, ``pctN`` a fraction in percent, ``int`` with thousands separators; by
    default integers get separators, floats three significant digits, None "n/a"."""
    if value is None:
        return "n/a"
    if isinstance(value, bool) or isinstance(value, str):
        if fmt:
            raise ReportError(f"format {fmt!r} given for the text {value!r}")
        return str(value).lower() if isinstance(value, bool) else value
    v = float(value)
    if math.isnan(v):
        raise ReportError("the value is NaN")
    if fmt is None:
        return f"{int(value):,}" if isinstance(value, int) else format_value(v, "sig3")
    m = _FORMAT.fullmatch(fmt)
    if m is None:
        raise ReportError(f"unknown format {fmt!r}; valid: sciN, sigN, fixN, pctN, int")
    kind, digits = m.group(1), int(m.group(2) or 0)
    if kind is None:
        return f"{round(v):,}"
    if kind == "fix":
        return f"{v:.{digits}f}"
    if kind == "pct":
        return f"{100.0 * v:.{digits}f} %"
    if v == 0:
        return "0"
    if kind == "sci":
        mant, exp = f"{v:.{digits - 1}e}".split("e")
        return f"{mant}e{int(exp)}"
    decimals = max(digits - 1 - math.floor(math.log10(abs(v))), 0)
    return f"{round(v, decimals):.{decimals}f}"


def _source_line(r: Result) -> str:
    p = r.doc.get("provenance") or {}
    parts = [f"result file `{r.path}`"]
    commit = str(p.get("commit") or "")
    parts.append(f"code {commit[:7]}" if commit and commit != "unknown" else "commit not recorded")
    if p.get("clean_tree") is False:
        parts.append("**uncommitted changes in the tree**")
    if p.get("machine"):
        parts.append(str(p["machine"]))
    versions = p.get("versions") or {}
    parts += [f"{k} {versions[k]}" for k in ("numpy", "gymnasium") if versions.get(k)]
    line = f"Produced by `{str(p.get('command', '')).strip()}`; " + ", ".join(parts) + "."
    if r.stale:
        line += f" **{STALE_MARK} stale**: code it ran has changed (`panda-ilc report --stale`)."
    return line


# --------------------------------------------------------------------------- rendering
@dataclass
class Rendered:
    """A rendered block: the text, where each value landed, and the result files it read."""

    text: str
    facts: list[tuple[int, str, str, str]] = field(default_factory=list)
    """(line number in ``text``, placeholder, value, result file) for every value."""
    used: set[tuple[str, str]] = field(default_factory=set)
    """(result name, summary key or ``table:key``) of everything the block rendered."""
    sources: dict[str, Result] = field(default_factory=dict)


def render(
    template: str, found: Mapping[str, Result] | None = None, *, root: Path = REPO_ROOT,
    allow_dirty: bool = False,
) -> Rendered:  # fmt: skip
    """Fill ``template`` from the result files (default: those under ``root``); refuses files
    made from a dirty tree unless ``allow_dirty`` (:class:`DirtyResultError` lists them)."""
    found = results(root) if found is None else found
    out = Rendered(text="")
    pieces: list[str] = []
    marked = False
    pos = 0

    def result(name: str, where: str) -> Result:
        if name not in found:
            raise ReportError(f"{where}: no result file is named {name!r}; known: "
                              f"{', '.join(sorted(found))}")  # fmt: skip
        errors = found[name].doc.get("errors")
        if errors:
            raise ReportError(f"{found[name].path}: the run recorded {len(errors)} failed "
                              "cell(s); not rendered")  # fmt: skip
        out.sources[name] = found[name]
        return found[name]

    for m in _PLACEHOLDER.finditer(template):
        pieces.append(template[pos : m.start()])
        pos = m.end()
        key = m.group(1)
        where = f"template {{{{{key}}}}}"
        kind, _, rest = (
            key.rpartition(":") if key.startswith(("table:", "source:")) else ("", "", key)
        )
        if kind == "source":
            pieces.append(_source_line(result(rest, where)))
            continue
        name, _, sub = rest.partition(".")
        r = result(name, where)
        if kind == "table":
            tables = r.doc.get("tables") or {}
            if sub not in tables:
                raise ReportError(f"{where}: {r.path} has no table {sub!r}")
            out.used.add((name, f"table:{sub}"))
            text = str(tables[sub]).strip()
            if r.stale:
                text += f"\n\n{STALE_MARK} This table's result file is stale."
                marked = True
            pieces.append(text)
            continue
        sub, _, fmt = sub.partition(":")
        if sub not in r.values:
            raise ReportError(f"{where}: {r.path} has no value {sub!r}")
        try:
            text = format_value(r.values[sub], fmt or None)
        except (ReportError, TypeError, ValueError) as exc:
            raise ReportError(f"{where} ({r.path}): {exc}") from exc
        out.used.add((name, sub))
        line = "".join(pieces).count("\n") + 1
        out.facts.append((line, key, text, r.path))
        if r.stale:
            text += STALE_MARK
            marked = True
        pieces.append(text)
    pieces.append(template[pos:])
    if marked:
        pieces.append(f"\n{STALE_MARK} read from a result file whose code has changed since it "
                      "was run: `panda-ilc report --stale` lists them and the command to "
                      "re-run.\n")  # fmt: skip
    out.text = "".join(pieces)
    dirty = sorted(r.path for r in out.sources.values()
                   if (r.doc.get("provenance") or {}).get("clean_tree") is False)  # fmt: skip
    if dirty and not allow_dirty:
        raise DirtyResultError(dirty)
    return out


# --------------------------------------------------------------------------- blocks
@dataclass(frozen=True)
class Block:
    """A rendered region of a page: the text between its begin marker's end (``start``) and its
    end marker (``end``), filled from ``docs/templates/NAME.md``; ``line`` is the begin
    marker's (1-based)."""

    file: str
    name: str
    start: int
    end: int
    line: int


@dataclass(frozen=True)
class Mismatch:
    """A line of a rendered block that differs from the rendering."""

    line: int
    expected: str
    found: str
    facts: tuple[tuple[str, str, str, str], ...]
    """(placeholder, value from the file, value found in the page, file) on that line."""
    file: str = "README.md"
    block: str = README_BLOCK

    def describe(self) -> str:
        """One message per differing value, or the whole line when no value differs."""
        where = f"{self.file}: block '{self.block}' line {self.line}"
        if self.facts:
            return "\n".join(
                f"{where}: {{{{{name}}}}} is {value} in {file} but {self.file} says {found}"
                for name, value, found, file in self.facts
            )
        return (
            f"{where} differs from docs/templates/{self.block}.md:\n"
            f"  expected: {self.expected}\n  found:    {self.found}"
        )


def pages(root: Path) -> list[Path]:
    """README.md and the pages of docs/ (the templates and docs/benchmarks/ aside)."""
    skip = (root / "docs" / "templates", root / "docs" / "benchmarks")
    docs = sorted(p for p in (root / "docs").rglob("*.md") if not any(d in p.parents for d in skip))
    return [p for p in [root / "README.md", *docs] if p.is_file()]


def templates(root: Path) -> dict[str, Path]:
    """Block name -> template file (``docs/templates/NAME.md``)."""
    return {p.stem: p for p in sorted((root / "docs" / "templates").glob("*.md"))}


def blocks(text: str, file: str) -> list[Block]:
    """The blocks of one page in order: README.md's results section (exactly one
    ``MARK_START`` ... ``MARK_END``) and every ``report:begin``/``report:end`` pair, each
    marker on a line of its own (a marker quoted inside a line is text), not nested."""
    found: list[Block] = []
    if file == "README.md":
        start, end = text.find(MARK_START), text.find(MARK_END)
        if start < 0 or end < start or text.count(MARK_START) != 1 or text.count(MARK_END) != 1:
            raise ReportError(f"{file}: needs exactly one '{MARK_START}' ... '{MARK_END}' region")
        found.append(Block(file, README_BLOCK, start + len(MARK_START), end,
                           text[:start].count("\n") + 1))  # fmt: skip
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


def _each_block(
    root: Path, allow_dirty: bool
) -> list[tuple[Path, str, list[tuple[Block, Rendered]]]]:
    found = results(root)
    known = templates(root)
    out = []
    for page in pages(root):
        rel = page.relative_to(root).as_posix()
        text = page.read_text()
        done = []
        for block in blocks(text, rel):
            if block.name not in known:
                raise ReportError(
                    f"{rel}:{block.line}: unknown block '{block.name}'; the templates in "
                    f"docs/templates/ are: {', '.join(sorted(known)) or 'none'}"
                )
            tpl = known[block.name].read_text()
            done.append((block, render(tpl, found, root=root, allow_dirty=allow_dirty)))
        out.append((page, text, done))
    return out


def _merge(parts: Sequence[Rendered]) -> Rendered:
    out = Rendered(text="")
    for r in parts:
        out.facts.extend(r.facts)
        out.used |= r.used
        out.sources.update(r.sources)
    return out


def write(root: Path = REPO_ROOT, *, allow_dirty: bool = False) -> Rendered:
    """Rewrite every block of README.md and docs/ under ``root``; the renderings, merged."""
    parts: list[Rendered] = []
    for page, text, done in _each_block(root, allow_dirty):
        pieces, pos = [], 0
        for block, rendered in done:
            parts.append(rendered)
            pieces += [text[pos : block.start], _body(rendered)]
            pos = block.end
        if done:
            page.write_text("".join(pieces) + text[pos:])
    return _merge(parts)


def unused(root: Path, rendered: Rendered) -> list[str]:
    """The summary values and tables of the (non-historical) result files that no block
    renders: a result file holds what the pages show, nothing else."""
    out = []
    for r in results(root).values():
        if r.changed is None:
            continue
        keys = set(_flatten(r.doc.get("summary") or {}))
        keys |= {f"table:{t}" for t in r.doc.get("tables") or {}}
        out += [f"{r.path}: {k}" for k in sorted(keys) if (r.name, k) not in rendered.used]
    return out


def check(root: Path = REPO_ROOT, *, allow_dirty: bool = False) -> tuple[list[Mismatch], Rendered]:
    """The lines of every block that differ from a fresh rendering, and the renderings."""
    out: list[Mismatch] = []
    parts: list[Rendered] = []
    for _, text, done in _each_block(root, allow_dirty):
        for block, rendered in done:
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
                if re.search(r"(?<![\w.])" + re.escape(value) + r"(?![\w.]*\d)", found) is None
            ]
            out.append(Mismatch(block.line + min(j, b1), expected, found, tuple(facts),
                                block.file, block.name))  # fmt: skip
    return out


def _differing(expected: str, found: str) -> str:
    """The numbers of ``found`` that ``expected`` does not have (what was edited)."""
    want = set(_NUMBER.findall(expected))
    extra = [n for n in _NUMBER.findall(found) if n not in want]
    return ", ".join(extra) if extra else repr(found.strip())


# --------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``panda-ilc report``."""
    what = p.add_mutually_exclusive_group()
    what.add_argument(
        "--check", action="store_true", help="exit 1 when a block differs from the files"
    )
    what.add_argument(
        "--stale", action="store_true", help="list the result files whose code changed; 1 if any"
    )
    p.add_argument(
        "--allow-dirty", action="store_true", help="accept result files made from a dirty tree"
    )
    p.add_argument("--root", type=Path, default=REPO_ROOT, help=argparse.SUPPRESS)


def _print_stale(root: Path) -> int:
    found = results(root)
    old = [r for r in found.values() if r.stale]
    for r in old:
        cmd = (r.doc.get("provenance") or {}).get("command", "?")
        files = ", ".join(r.changed[:4]) + (", ..." if len(r.changed) > 4 else "")  # type: ignore[index]
        print(f"{r.path} ({r.name}): {len(r.changed or [])} changed: {files}\n    re-run: {cmd}")
    hist = sum(r.changed is None for r in found.values())
    print(f"{len(old)} of {len(found)} result files stale ({hist} historical, not checked)",
          file=sys.stderr)  # fmt: skip
    return 1 if old else 0


def main(args: argparse.Namespace) -> int:
    """Rewrite every block, or ``--check`` / ``--stale``; 1 on a difference or a stale file."""
    root: Path = args.root
    if args.stale:
        return _print_stale(root)
    if args.check:
        mismatches, rendered = check(root, allow_dirty=args.allow_dirty)
        for m in mismatches:
            print(m.describe(), file=sys.stderr)
        left = unused(root, rendered)
        for u in left:
            print(f"panda-ilc report --check: rendered nowhere: {u}", file=sys.stderr)
        if mismatches or left:
            print(f"panda-ilc report --check: {len(mismatches)} line(s) differ from the result "
                  f"files, {len(left)} value(s) rendered nowhere; run `panda-ilc report`",
                  file=sys.stderr)  # fmt: skip
            return 1
        print("the rendered blocks of README.md and docs/ match the committed result files")
        return 0
    rendered = write(root, allow_dirty=args.allow_dirty)
    print(f"rewrote the blocks of README.md and docs/ under {root}: {len(rendered.facts)} values "
          f"from {len(rendered.sources)} result files")  # fmt: skip
    return 0

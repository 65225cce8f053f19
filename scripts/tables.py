"""The one CSV writer and the one markdown-table writer of the scripts.

CSV files are written with :class:`csv.DictWriter` (``\\r\\n`` line ends, empty cells for missing
values and None), atomically (a temporary file renamed into place), so a reader never sees half
a file. Markdown tables are GitHub tables: a header row, a ``|---|`` rule, one row per line.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "columns_of",
    "markdown_table",
    "read_csv",
    "where",
    "write_csv",
    "write_text",
]


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, creating the parent directories."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def columns_of(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """Every key of ``rows``, in the order they first appear."""
    keys: dict[str, None] = {}
    for r in rows:
        keys.update(dict.fromkeys(r))
    return list(keys)


def write_csv(
    path: Path, rows: Sequence[Mapping[str, Any]], fieldnames: Sequence[str] | None = None
) -> None:
    """``rows`` as CSV with a header: the columns are ``fieldnames`` (default: every key of the
    rows, see :func:`columns_of`); a missing value or None is an empty cell."""
    buf = io.StringIO()
    fields = list(fieldnames) if fieldnames is not None else columns_of(rows)
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    write_text(Path(path), buf.getvalue())


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A GitHub markdown table of ``header`` and the already formatted cells of ``rows``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _cell(value: str) -> Any:
    if value == "":
        return None
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return {"True": True, "False": False}.get(value, value)


def read_csv(path: Path) -> list[dict[str, Any]]:
    """The rows of a CSV file written by :func:`write_csv`, numbers and booleans converted back
    (an empty cell is None)."""
    with open(path, newline="") as fh:
        return [{k: _cell(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def where(rows: Iterable[Mapping[str, Any]], **match: Any) -> list[Mapping[str, Any]]:
    """The rows whose columns equal ``match`` (numbers compared as floats)."""

    def ok(r: Mapping[str, Any]) -> bool:
        for k, want in match.items():
            have = r.get(k)
            if isinstance(want, int | float) and isinstance(have, int | float):
                if float(want) != float(have):
                    return False
            elif have != want:
                return False
        return True

    return [r for r in rows if ok(r)]

"""Error classes of the scripts that read committed result files (``panda-ilc report``)."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["DirtyResultError", "ReportError"]


class ReportError(RuntimeError):
    """A rendered figure cannot be produced from the committed result files (missing file,
    a selector that matches nothing or several values, an unknown placeholder, no markers)."""


class DirtyResultError(ReportError):
    """Result files whose provenance says they were made from a tree with uncommitted changes."""

    def __init__(self, files: Sequence[str]) -> None:
        self.files = list(files)
        listed = "\n  ".join(self.files)
        super().__init__(
            f"{len(self.files)} result file(s) were made from a dirty tree (clean_tree false); "
            f"re-run them from a clean commit or pass --allow-dirty:\n  {listed}"
        )

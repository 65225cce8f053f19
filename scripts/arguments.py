"""Command-line arguments the way every ``panda-ilc`` verb (and ``python -m scripts.demo``) reads
them: a mistake gets one line on stderr and exit status 2, never a traceback or a usage dump, and
a name that is not known gets the closest valid one and the full list.

::

    p = ArgumentParser(prog="panda-ilc demo")
    p.add_argument("--scenario", type=name_of("scenario", SCENARIOS), default="paper")

``panda-ilc demo --scenario papr`` then prints ``panda-ilc demo: argument --scenario: unknown
scenario 'papr'; did you mean 'paper'? valid: conflict_at_start, ...`` and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import NoReturn

from panda_ilc_env.errors import unknown_name_message

__all__ = ["ArgumentParser", "fail", "name_of", "renamed_message"]


class ArgumentParser(argparse.ArgumentParser):
    """:class:`argparse.ArgumentParser` whose errors are one line: ``<prog>: <message> (--help
    lists the options)`` on stderr, exit status 2. Subcommand parsers made by
    ``add_subparsers`` are of this class too."""

    def error(self, message: str) -> NoReturn:
        """Print ``message`` as one line and exit with status 2 (argparse's convention)."""
        line = " ".join(message.split())
        self.exit(2, f"{self.prog}: {line} (--help lists the options)\n")


def renamed_message(kind: str, old: str, new: str) -> str:
    """The one line for a name that was renamed: the new name, never a silent alias."""
    return f"{kind} {old!r} is now called {new!r} (names are slugs, usable unquoted)"


def name_of(
    kind: str,
    valid: Iterable[str] | Callable[[], Iterable[str]],
    renamed: Mapping[str, str] | None = None,
) -> Callable[[str], str]:
    """An argparse ``type=`` that accepts only the names in ``valid`` (or a callable returning
    them, read when an argument is parsed); ``renamed`` maps former names to the current ones, to
    say so in the error. The error names the closest valid name (difflib) and lists them all."""

    def check(value: str) -> str:
        names = list(valid() if callable(valid) else valid)
        if value in names:
            return value
        if renamed and value in renamed:
            raise argparse.ArgumentTypeError(renamed_message(kind, value, renamed[value]))
        raise argparse.ArgumentTypeError(unknown_name_message(kind, value, names))

    check.__name__ = kind  # argparse names the type by it in its own messages
    return check


def fail(prog: str, message: str) -> int:
    """Print ``message`` as the one-line error of ``prog`` and return exit status 2."""
    print(f"{prog}: {' '.join(str(message).split())}", file=sys.stderr)
    return 2

"""Exceptions raised by the environment; all derive from :class:`PandaILCError`."""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = [
    "BestSafeSolverError",
    "InvalidActionError",
    "InvalidOptionError",
    "InvalidTaskError",
    "IterationEndedError",
    "PandaILCError",
    "RenderingUnavailableError",
    "RobotError",
    "RobotUnavailableError",
    "closest_name",
    "unknown_name_message",
]


def closest_name(name: str, valid: Iterable[str]) -> str | None:
    """The valid name closest to ``name`` (difflib's ratio, at least 0.6), or None."""
    matches = difflib.get_close_matches(str(name), list(valid), n=1, cutoff=0.6)
    return matches[0] if matches else None


def unknown_name_message(kind: str, name: str, valid: Iterable[str]) -> str:
    """The one-line message for a name the user typed that is not one of ``valid``: the closest
    match, if any, then every valid name, e.g. ``unknown scenario 'papr'; did you mean 'paper'?
    valid: paper, two_sided``. Every "unknown name" error of the packages and the CLI says it
    this way."""
    names = list(valid)
    near = closest_name(name, names)
    hint = f"; did you mean {near!r}?" if near is not None else ";"
    return f"unknown {kind} {name!r}{hint} valid: {', '.join(names)}"


class PandaILCError(Exception):
    """Base class of every error this package raises on purpose."""


class InvalidTaskError(PandaILCError, ValueError):
    """A reference, bound, duration or joint selection that cannot define a task."""


class InvalidOptionError(PandaILCError, ValueError):
    """A constructor argument or ``reset`` option outside its valid range or set of choices."""


class InvalidActionError(PandaILCError, ValueError):
    """An action with the wrong shape or a NaN/inf entry; it never reaches MuJoCo."""


class IterationEndedError(PandaILCError, RuntimeError):
    """``step`` was called after the iteration ended (or before the first ``reset``)."""


class RenderingUnavailableError(PandaILCError, RuntimeError):
    """No OpenGL context could be created, or no writer for the requested output is installed."""


class RobotUnavailableError(PandaILCError, ImportError):
    """The robot env was asked for but franky is not installed (``pip install
    'panda-ilc[robot]'``)."""


class RobotError(PandaILCError, RuntimeError):
    """The robot could not be reached, recovered or brought to the start pose (raised by the
    robot env's constructor and ``reset``; errors during an iteration end it instead)."""


class BestSafeSolverError(PandaILCError, RuntimeError):
    """The QP of the best safe trajectory (:mod:`panda_ilc_env.best_safe`) returned no answer
    that passes its residual checks."""

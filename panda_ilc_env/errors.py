"""Exceptions raised by the environment; all derive from :class:`PandaILCError`."""

from __future__ import annotations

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
]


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

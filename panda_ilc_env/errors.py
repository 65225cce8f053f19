"""Exceptions raised by the environment; all derive from :class:`PandaILCError`."""

from __future__ import annotations

__all__ = ["InvalidActionError", "InvalidTaskError", "PandaILCError"]


class PandaILCError(Exception):
    """Base class of every error this package raises on purpose."""


class InvalidTaskError(PandaILCError, ValueError):
    """A reference, bound, duration or joint selection that cannot define a task."""


class InvalidActionError(PandaILCError, ValueError):
    """An action with the wrong shape or a NaN/inf entry; it never reaches MuJoCo."""

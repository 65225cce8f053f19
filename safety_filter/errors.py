"""Exceptions raised by the safety filter; all derive from :class:`SafetyFilterError`."""

from __future__ import annotations

__all__ = [
    "CompilationWarning",
    "ConfigurationError",
    "InvalidMeasurementError",
    "InvalidNominalError",
    "SafetyFilterError",
    "SafetyFilterWarning",
]


class SafetyFilterError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigurationError(SafetyFilterError, ValueError):
    """An invalid filter option (order, alpha, reading, bounds, solver); the message lists the
    valid choices."""


class InvalidNominalError(SafetyFilterError, ValueError):
    """A nominal action with the wrong shape or a NaN/inf entry; it is never forwarded."""


class InvalidMeasurementError(SafetyFilterError, ValueError):
    """A position or velocity measurement with the wrong shape or a NaN/inf entry."""


class SafetyFilterWarning(UserWarning):
    """Something the filter cannot guarantee: e.g. no safe path from the start state."""


class CompilationWarning(SafetyFilterWarning):
    """About the compiled steps (:mod:`safety_filter.fastpath`): compiling them now, or running
    the Python path because they cannot be compiled or cached here."""

"""Model-free safety filters for PandaILC-v0 and for any robot loop (DHI-CBF and comparators).

``DHICBFSafetyFilter(env)`` wraps a gymnasium env; :class:`DHICBFFilter` is the same filter
without gymnasium (one call per control step). See docs/method_filter.md for the readings.
"""

from __future__ import annotations

from safety_filter.core import DEFAULT_ALPHA, PAPER_ALPHA, READINGS, DHICBFFilter, FilterRecord
from safety_filter.errors import (
    ConfigurationError,
    InvalidMeasurementError,
    InvalidNominalError,
    SafetyFilterError,
)
from safety_filter.qp import QPSolution
from safety_filter.wrapper import DHICBFSafetyFilter, SafetyFilterWrapper

__all__ = [
    "DEFAULT_ALPHA",
    "PAPER_ALPHA",
    "READINGS",
    "ConfigurationError",
    "DHICBFFilter",
    "DHICBFSafetyFilter",
    "FilterRecord",
    "InvalidMeasurementError",
    "InvalidNominalError",
    "QPSolution",
    "SafetyFilterError",
    "SafetyFilterWrapper",
]

"""Model-free safety filters for PandaILC-v0 and for any robot loop (DHI-CBF and comparators).

``DHICBFSafetyFilter(env)`` wraps a gymnasium env; :class:`DHICBFFilter` is the same filter
without gymnasium (one call per control step). See docs/method_filter.md for the readings.
"""

from __future__ import annotations

from safety_filter.barrier import BrakingClassK
from safety_filter.core import (
    CONSTANT_ALPHA,
    DEFAULT_ALPHA,
    PAPER_ALPHA,
    READINGS,
    DHICBFFilter,
    FilterRecord,
)
from safety_filter.errors import (
    ConfigurationError,
    InvalidMeasurementError,
    InvalidNominalError,
    SafetyFilterError,
)
from safety_filter.qp import QPSolution
from safety_filter.wrapper import DHICBFSafetyFilter, SafetyFilterWrapper

__all__ = [
    "CONSTANT_ALPHA",
    "DEFAULT_ALPHA",
    "PAPER_ALPHA",
    "READINGS",
    "BrakingClassK",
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

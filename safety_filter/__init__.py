"""Model-free safety filters for PandaILC-v0 and for any robot loop (DHI-CBF and comparators).

``DHICBFSafetyFilter(env)`` wraps a gymnasium env; :class:`DHICBFFilter` is the same filter
without gymnasium (one call per control step): ``import safety_filter`` needs neither gymnasium
nor MuJoCo (the wrapper and the MuJoCo oracle are loaded on first use). See
docs/method_filter.md; task-space constraints (:class:`HalfSpace`, :class:`Sphere`, :class:`Box`)
and their pieces: docs/method_task_space.md.
"""

from __future__ import annotations

from typing import Any

from safety_filter.barrier import BrakingCurve
from safety_filter.constraints import Box, HalfSpace, Sphere
from safety_filter.core import (
    VELOCITY_SOURCES,
    DHICBFFilter,
    FilterFactory,
    FilterRecord,
    PlantEstimate,
    VelocitySource,
)
from safety_filter.errors import (
    ConfigurationError,
    InvalidMeasurementError,
    InvalidNominalError,
    SafetyFilterError,
    SafetyFilterWarning,
)
from safety_filter.options import FilterOptions
from safety_filter.qp import QPSolution

__all__ = [
    "VELOCITY_SOURCES",
    "Box",
    "BrakingCurve",
    "ConfigurationError",
    "DHICBFFilter",
    "DHICBFSafetyFilter",
    "FilterFactory",
    "FilterOptions",
    "FilterRecord",
    "HalfSpace",
    "InvalidMeasurementError",
    "InvalidNominalError",
    "PlantEstimate",
    "QPSolution",
    "SafetyFilterError",
    "SafetyFilterWarning",
    "SafetyFilterWrapper",
    "Sphere",
    "VelocitySource",
]

_LAZY = {"DHICBFSafetyFilter", "SafetyFilterWrapper"}


def __getattr__(name: str) -> Any:
    # the gymnasium wrappers are imported on first use, so the core works without gymnasium
    if name in _LAZY:
        from safety_filter import wrapper

        return getattr(wrapper, name)
    raise AttributeError(f"module 'safety_filter' has no attribute {name!r}")

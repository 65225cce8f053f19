"""The options of :class:`~safety_filter.core.DHICBFFilter`, validated in one place.

``FilterOptions(**kwargs)`` checks every option when it is made and raises
:class:`~safety_filter.errors.ConfigurationError` naming the option and its valid range; an
unknown keyword raises too, listing the valid ones (:func:`options_from`). The options that
depend on the control period (``alpha2``, a constant ``alpha1``: at most 1/dt) are checked by
:meth:`FilterOptions.check_period`.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from safety_filter.backends import BACKENDS, Backend
from safety_filter.errors import ConfigurationError, SafetyFilterWarning

__all__ = [
    "ALPHA1_CHOICES",
    "AXES",
    "BACKENDS",
    "OPTION_NAMES",
    "ORDERS",
    "VELOCITY_SOURCES",
    "Axis",
    "Backend",
    "FilterOptions",
    "VelocitySource",
    "options_from",
]

VelocitySource = Literal["auto", "measured", "estimated"]
VELOCITY_SOURCES: tuple[str, ...] = ("auto", "measured", "estimated")
Axis = Literal["time", "iteration"]
AXES: tuple[str, ...] = ("time", "iteration")
"""Valid ``axis``: the barrier's difference along time or along iterations."""
ORDERS: tuple[int, ...] = (1, 2)
"""Valid ``order``: 1 (first-order CBF) or 2 (the default)."""
ALPHA1_CHOICES = '"braking" (the default) or a constant gain > 0 in 1/s'
"""What ``alpha1`` accepts."""


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigurationError(f"{name} must be a number, got {value!r}")
    return float(value)


def _positive(name: str, value: Any, *, upper: float | None = None, unit: str = "") -> float:
    v = _number(name, value)
    if not (math.isfinite(v) and v > 0.0) or (upper is not None and v > upper):
        rng = f"(0, {upper:g}]" if upper is not None else "> 0"
        raise ConfigurationError(f"{name} must be a finite number {rng}{unit}, got {value!r}")
    return v


def _steps(name: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigurationError(f"{name} must be an integer in {low}…{high}, got {value!r}")
    if not low <= int(value) <= high:
        raise ConfigurationError(f"{name} must be an integer in {low}…{high}, got {value!r}")
    return int(value)


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigurationError(f"{name} must be True or False, got {value!r}")
    return value


@dataclass(frozen=True)
class FilterOptions:
    """Every option of :class:`~safety_filter.core.DHICBFFilter` (docs/method_filter.md,
    "Options"); made by keyword, validated at construction, immutable.

    Attributes:
        gain_range: prior range of the input gain b = 1/inertia (rad/s² per N·m).
        braking_fraction: share of the capacity the braking curve α_1 plans with.
        envelope_fraction: share of the capacity the look-ahead envelope may use.
        slope: κ, the slope of α_1 at the bound (1/s).
        alpha2: α_2 (1/s), at most 1/dt.
        order: 2 (``Γ_2(k) ≥ 0``) or 1 (``Γ_1(k+1) ≥ 0``).
        alpha1: "braking" or a constant gain c (1/s), at most 1/dt; with ``axis="iteration"``
            α per iteration in (0, 1], dimensionless.
        axis: "time" or "iteration" (``order=1`` and a number ``alpha1`` only).
        look_ahead: rows on the bound's envelope (True) or on the bound itself.
        confidence: standard deviations in every margin and confidence bound.
        input_delay: steps between sending an input and the plant applying it (0…100), or
            "auto" (the whole loop delay, estimated in 0…``max_input_delay``).
        sensing_delay: steps by which a measurement is old when it arrives (0…100), or
            "unknown". The rows replay the inputs of both delays; the bound is taken where the
            new input first acts, which needs the split: with "unknown" the tightest bound
            over the possible times is used.
        max_hold: control periods an input may be held before the next one replaces it (a
            late cycle: franky holds the last torque up to its 50 ms watchdog); the rows keep
            the barrier for that long under the held input (1…200; 1: the next period only).
        change_steps: consecutive moving steps in which the observed acceleration leaves what
            the identified model explains (gain interval, residual band) that mean the plant
            changed: the joint's model widens to the prior and is identified afresh from then
            on (0: no change detection; 1…10000).
        max_input_delay: largest delay "auto" considers (0…100 steps).
        velocity: "measured", "estimated" or "auto".
        noise_prior: position noise (rad) assumed before the data tell.
        noise_floor: smallest position noise (rad) ever assumed.
        jerk: the observer's largest acceleration change per step (rad/s² per step).
        input_noise: largest input noise (N·m) the sensor noise may cause through the rows.
        identify: identify b and the residual from data.
        refit_interval: steps between identifications in the first iteration (≥ 50).
        deceleration_floor: smallest planned deceleration (rad/s²).
        backend: "python", "numba" or "auto".
    """

    gain_range: tuple[float, float] = (0.1, 100.0)
    braking_fraction: float = 0.5
    envelope_fraction: float = 0.3
    slope: float = 30.0
    alpha2: float = 30.0
    order: Literal[1, 2] = 2
    alpha1: Literal["braking"] | float = "braking"
    axis: Axis = "time"
    look_ahead: bool = True
    confidence: float = 3.0
    input_delay: int | Literal["auto"] = "auto"
    max_input_delay: int = 5
    sensing_delay: int | Literal["unknown"] = 0
    max_hold: int = 1
    change_steps: int = 20
    velocity: VelocitySource = "auto"
    noise_prior: float = 1e-4
    noise_floor: float = 1e-9
    jerk: float = 0.5
    input_noise: float = 0.02
    identify: bool = True
    refit_interval: int = 500
    deceleration_floor: float = 1e-3
    backend: Backend = "auto"

    def __post_init__(self) -> None:
        put = object.__setattr__  # frozen: the checked values replace the given ones
        try:
            b_lo, b_hi = (float(x) for x in self.gain_range)
        except (TypeError, ValueError):
            raise ConfigurationError(
                f"gain_range must be (low, high) in rad/s² per N·m, got {self.gain_range!r}"
            ) from None
        if not (0.0 < b_lo < b_hi < math.inf):
            raise ConfigurationError(
                f"gain_range needs 0 < low < high < inf (rad/s² per N·m), got {self.gain_range!r}"
            )
        put(self, "gain_range", (b_lo, b_hi))
        for name in ("braking_fraction", "envelope_fraction"):
            put(self, name, _positive(name, getattr(self, name), upper=1.0))
        if self.braking_fraction + self.envelope_fraction > 1.0:
            raise ConfigurationError(
                "braking_fraction + envelope_fraction must be <= 1 (the capacity is shared), "
                f"got {self.braking_fraction} + {self.envelope_fraction}"
            )
        put(self, "slope", _positive("slope", self.slope, unit=" (1/s)"))
        put(self, "alpha2", _positive("alpha2", self.alpha2, unit=" (1/s)"))
        if isinstance(self.order, bool) or self.order not in ORDERS:
            raise ConfigurationError(
                f"order must be one of {', '.join(map(str, ORDERS))}, got {self.order!r}"
            )
        put(self, "order", int(self.order))
        if self.axis not in AXES:
            raise ConfigurationError(f"axis must be one of {', '.join(AXES)}, got {self.axis!r}")
        self._check_alpha1(put)
        _flag("look_ahead", self.look_ahead)
        put(self, "confidence", _positive("confidence", self.confidence))
        if self.input_delay != "auto":
            try:
                put(self, "input_delay", _steps("input_delay", self.input_delay, 0, 100))
            except ConfigurationError:
                raise ConfigurationError(
                    'input_delay must be "auto" or an integer number of steps in 0…100, got '
                    f"{self.input_delay!r}"
                ) from None
        put(self, "max_input_delay", _steps("max_input_delay", self.max_input_delay, 0, 100))
        if self.sensing_delay != "unknown":
            try:
                put(self, "sensing_delay", _steps("sensing_delay", self.sensing_delay, 0, 100))
            except ConfigurationError:
                raise ConfigurationError(
                    'sensing_delay must be "unknown" or an integer number of steps in 0…100, got '
                    f"{self.sensing_delay!r}"
                ) from None
        put(self, "max_hold", _steps("max_hold", self.max_hold, 1, 200))
        put(self, "change_steps", _steps("change_steps", self.change_steps, 0, 10000))
        if self.velocity not in VELOCITY_SOURCES:
            raise ConfigurationError(
                f"unknown velocity source {self.velocity!r}; valid: {', '.join(VELOCITY_SOURCES)}"
            )
        for name in ("noise_prior", "noise_floor", "jerk", "input_noise", "deceleration_floor"):
            put(self, name, _positive(name, getattr(self, name)))
        _flag("identify", self.identify)
        if isinstance(self.refit_interval, bool) or not (
            isinstance(self.refit_interval, int | np.integer) and self.refit_interval >= 50
        ):
            raise ConfigurationError(
                f"refit_interval must be an integer >= 50 steps, got {self.refit_interval!r}"
            )
        put(self, "refit_interval", int(self.refit_interval))
        if not isinstance(self.backend, str) or self.backend not in BACKENDS:
            raise ConfigurationError(
                f"unknown backend {self.backend!r}; valid: {', '.join(BACKENDS)}"
            )
        self._warn_if_implausible()

    def _warn_if_implausible(self) -> None:
        """Valid but probably not meant: said once, as :class:`SafetyFilterWarning`."""
        notes = []
        if self.confidence < 1.0:
            notes.append(
                f"confidence={self.confidence:g}: the margins and intervals cover less than one "
                "standard deviation of what the data allow (3 is the default)"
            )
        b_lo, b_hi = self.gain_range
        if b_hi / b_lo > 1e5 or b_lo < 1e-3 or b_hi > 1e4:
            notes.append(
                f"gain_range={self.gain_range}: inertias from {1 / b_hi:.3g} to {1 / b_lo:.3g} "
                "kg·m²; the first iteration plans with the lower end and brakes almost at once"
            )
        if self.noise_prior > 1e-2:
            notes.append(
                f"noise_prior={self.noise_prior:g} rad: the first margins are that wide "
                "(1e-4 is the default)"
            )
        if notes:
            warnings.warn("; ".join(notes), SafetyFilterWarning, stacklevel=4)

    def _check_alpha1(self, put: Any) -> None:
        alpha1 = self.alpha1
        if self.axis == "iteration":
            ok = self.order == 1 and not isinstance(alpha1, str | bool)
            try:
                a_it = float(alpha1) if ok else math.nan
            except (TypeError, ValueError):
                a_it = math.nan
            if not (0.0 < a_it <= 1.0):
                raise ConfigurationError(
                    'axis="iteration" needs order=1 and alpha1 a number in (0, 1] (α per '
                    f"iteration, dimensionless), got order={self.order!r}, alpha1={alpha1!r}"
                )
            put(self, "alpha1", a_it)
        elif isinstance(alpha1, str):
            if alpha1 != "braking":
                raise ConfigurationError(f"alpha1 must be {ALPHA1_CHOICES}, got {alpha1!r}")
        else:
            try:
                put(self, "alpha1", _positive("alpha1", alpha1))
            except ConfigurationError:
                raise ConfigurationError(
                    f"alpha1 must be {ALPHA1_CHOICES}, got {alpha1!r}"
                ) from None

    def check_period(self, dt: float) -> None:
        """The options bounded by the control period ``dt`` (s): ``alpha2`` and a constant
        time-axis ``alpha1`` at most 1/dt."""
        if self.alpha2 > 1.0 / dt:
            raise ConfigurationError(
                f"alpha2 must be a finite number in (0, {1.0 / dt:g}] (1/s, at most 1/dt), got "
                f"{self.alpha2!r}"
            )
        if self.axis == "time" and isinstance(self.alpha1, float) and self.alpha1 > 1.0 / dt:
            raise ConfigurationError(
                f"alpha1 must be {ALPHA1_CHOICES} (at most 1/dt = {1.0 / dt:g}), got "
                f"{self.alpha1!r}"
            )

    def replace(self, **changes: Any) -> FilterOptions:
        """A copy with ``changes`` (validated)."""
        return options_from(dataclasses.asdict(self) | changes)


OPTION_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(FilterOptions))
"""The names of the filter's options, in the order of :class:`FilterOptions`."""


def options_from(kwargs: dict[str, Any]) -> FilterOptions:
    """:class:`FilterOptions` from keyword arguments; an unknown one raises
    :class:`~safety_filter.errors.ConfigurationError` listing the valid ones."""
    unknown = sorted(set(kwargs) - set(OPTION_NAMES))
    if unknown:
        raise ConfigurationError(
            f"unknown filter option{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}; "
            f"valid: {', '.join(OPTION_NAMES)}"
        )
    return FilterOptions(**kwargs)

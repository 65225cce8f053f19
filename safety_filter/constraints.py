"""Task-space constraints: keep a point of the arm (a site) behind a plane, inside a box, out of
(or inside) a sphere.

Every constraint is a list of scalar *rows* of one form,

    h(p, t) = β(t) − φ(p) ≥ 0,

with φ a smooth function of the site position p (m) and β(t) (m) a bound that depends on time
only. The split is what lets the filter treat a row as it treats a joint bound: φ is the
"constrained coordinate" (its rate and acceleration follow from the kinematics) and β the bound
whose whole trajectory is known at the start of an iteration, so the joint filter's look-ahead
envelope applies to it unchanged. A joint bound is the special case φ = ±q_j (J = ±e_j).

=================== ================================ ======================== ==============
constraint          φ(p)                             β(t)                     rows
=================== ================================ ======================== ==============
``HalfSpace``       n̂·p                              offset(t)/‖n‖            1
``Sphere`` outside  −‖p − c‖                          −r                       1
``Sphere`` inside   ‖p − c‖                           r                        1
``Box``             ±p_i (one row per finite side)   ±upper_i / ∓lower_i      ≤ 6
=================== ================================ ======================== ==============

The rows need, per step, φ, its gradient ∇φ (3,), and an upper bound of the curvature term
ṗᵀ∇²φ ṗ over the velocities the data allow (the acceleration of φ is ∇φ·p̈ + ṗᵀ∇²φ ṗ): 0 for
planes, ≤ 0 outside a sphere (moving along it increases the distance), ≥ 0 inside one.

:meth:`Constraint.barrier` gives the user-level view, h, ∇_p h and ∂h/∂t, vectorised over a
trajectory of times.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.errors import ConfigurationError

__all__ = [
    "SPHERE_KEEPS",
    "Box",
    "Constraint",
    "HalfSpace",
    "Offset",
    "RowGeometry",
    "Sphere",
    "SphereKeep",
    "TaskConstraint",
    "validate_constraints",
]

SphereKeep = Literal["outside", "inside"]
SPHERE_KEEPS: tuple[str, ...] = ("outside", "inside")
"""Valid ``keep`` of :class:`Sphere`."""

Offset = float | Callable[[NDArray[np.float64]], ArrayLike]
"""A bound in metres: a number, or a callable of time t (s) returning metres (vectorised over
an array of t, or called once per sample when it is not)."""

_TIME_STEP_FD = 1e-6  # s, for ∂h/∂t of a callable offset


class RowGeometry(NamedTuple):
    """The rows of one constraint at one site position (R rows).

    Attributes:
        phi: φ(p) (m), shape (R,).
        grad: ∇φ(p) (dimensionless), shape (R, 3).
        curvature: an upper bound of ṗᵀ∇²φ(p)ṗ (m/s²) over ‖ṗ − ṗ̂‖ ≤ δ, shape (R,).
    """

    phi: NDArray[np.float64]
    grad: NDArray[np.float64]
    curvature: NDArray[np.float64]


def _vector3(value: ArrayLike, what: str, owner: str) -> NDArray[np.float64]:
    if isinstance(value, str | bytes | bool):
        raise ConfigurationError(f"{owner}: {what} must be 3 finite numbers (m), got {value!r}")
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigurationError(
            f"{owner}: {what} must be 3 finite numbers (m), got {value!r}"
        ) from None
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ConfigurationError(f"{owner}: {what} must be 3 finite numbers (m), got {value!r}")
    arr.flags.writeable = False
    return arr


def _site(site: object, owner: str) -> str:
    if not isinstance(site, str) or not site:
        raise ConfigurationError(
            f"{owner}: site must be the name of a site of the model (a non-empty string), "
            f"got {site!r}"
        )
    return site


def _number(value: object, what: str, owner: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigurationError(f"{owner}: {what} must be a finite number (m), got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigurationError(f"{owner}: {what} must be a finite number (m), got {value!r}")
    return v


def _evaluate_offset(offset: Offset, times: NDArray[np.float64], owner: str) -> NDArray[np.float64]:
    """The offset (m) at every time in ``times`` (s), checked finite."""
    if not callable(offset):
        return np.full(times.shape, float(offset))
    try:
        out = np.asarray(offset(times), dtype=np.float64)
    except Exception:
        out = None
    if out is None or out.shape != times.shape:
        try:
            call: Any = offset  # a scalar callable of t (s)
            out = np.array([float(call(float(t))) for t in times.reshape(-1)]).reshape(times.shape)
        except (TypeError, ValueError) as exc:
            raise ConfigurationError(
                f"{owner}: offset must be a number or a callable of t (s) returning metres; "
                f"calling it failed: {exc}"
            ) from None
    if not np.isfinite(out).all():
        bad = times[~np.isfinite(out)]
        raise ConfigurationError(
            f"{owner}: offset(t) is not finite at t = {bad.reshape(-1)[:3].tolist()} s"
        )
    return out


class Constraint:
    """The interface every task-space constraint gives the filter (see the module docstring).

    Attributes:
        site: the name of the site whose position p the rows constrain.
        n_rows: number of scalar rows R.
    """

    site: str
    n_rows: int

    def geometry(
        self, p: NDArray[np.float64], pdot: NDArray[np.float64], pdot_margin: float
    ) -> RowGeometry:
        """φ, ∇φ and the curvature bound at site position p (m) and velocity ṗ̂ (m/s), the true
        velocity being within ``pdot_margin`` (m/s) of ṗ̂."""
        raise NotImplementedError

    def bound(self, times: ArrayLike) -> NDArray[np.float64]:
        """β(t) (m) per row at the times (s): shape (R, len(times))."""
        raise NotImplementedError

    def barrier(
        self, p: ArrayLike, t: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The rows' ``h(p, t) = β(t) − φ(p)`` (m), ``∇_p h`` and ``∂h/∂t`` (m/s).

        Args:
            p: the site position (m), shape (3,).
            t: a time or a trajectory of times (s), shape () or (T,).

        Returns:
            ``(h, grad, dh_dt)`` of shapes (R, T) (or (R,) for a scalar t), (R, 3), like h.
        """
        pp = _vector3(p, "p", type(self).__name__)
        tt = np.asarray(t, dtype=np.float64)
        flat = np.atleast_1d(tt)
        geo = self.geometry(pp, np.zeros(3), 0.0)
        beta = self.bound(flat)
        h = beta - geo.phi[:, None]
        dh = (self.bound(flat + _TIME_STEP_FD) - self.bound(flat - _TIME_STEP_FD)) / (
            2.0 * _TIME_STEP_FD
        )
        if tt.ndim == 0:
            return h[:, 0], -geo.grad, dh[:, 0]
        return h, -geo.grad, dh


@dataclass(frozen=True, eq=False)
class HalfSpace(Constraint):
    """Keep ``normal · p_site ≤ offset(t)``: the site stays on the side of the plane that
    ``normal`` points away from.

    Args:
        normal: the plane's normal (any length > 0; normalised), pointing out of the safe side.
        offset: metres; a number or a callable of t (s). ``normal=(0, 0, -1), offset=-0.30``
            keeps z ≥ 0.30 m (a table).
        site: the constrained site of the model ("tcp" by default).

    Raises:
        ConfigurationError: a normal that is not 3 finite numbers of non-zero length, an offset
            that is neither a finite number nor a callable, an empty site.
    """

    normal: ArrayLike
    offset: Offset
    site: str = "tcp"
    n_rows: int = field(default=1, init=False)

    def __post_init__(self) -> None:
        owner = "HalfSpace"
        nv = _vector3(self.normal, "normal", owner)
        length = float(np.linalg.norm(nv))
        if not length > 1e-12:
            raise ConfigurationError(
                f"{owner}: normal must have a non-zero length, got {self.normal!r}"
            )
        unit = nv / length
        unit.flags.writeable = False
        object.__setattr__(self, "normal", unit)
        object.__setattr__(self, "_scale", 1.0 / length)
        if not callable(self.offset):
            object.__setattr__(self, "offset", _number(self.offset, "offset", owner))
        object.__setattr__(self, "site", _site(self.site, owner))

    def geometry(
        self, p: NDArray[np.float64], pdot: NDArray[np.float64], pdot_margin: float
    ) -> RowGeometry:
        n: NDArray[np.float64] = np.asarray(self.normal, dtype=np.float64)
        return RowGeometry(np.array([float(n @ p)]), n[None, :], np.zeros(1))

    def bound(self, times: ArrayLike) -> NDArray[np.float64]:
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        return (_evaluate_offset(self.offset, t, "HalfSpace") * self._scale)[None, :]  # type: ignore[attr-defined]

    def __repr__(self) -> str:
        off = "<callable>" if callable(self.offset) else f"{self.offset!r}"
        return f"HalfSpace(normal={_plain(self.normal)}, offset={off}, site={self.site!r})"


@dataclass(frozen=True, eq=False)
class Sphere(Constraint):
    """Keep the site outside (a keep-out zone) or inside a sphere.

    Args:
        center: the centre (m), 3 numbers.
        radius: the radius (m), > 0.
        site: the constrained site ("tcp" by default).
        keep: "outside" (the default) or "inside".

    Raises:
        ConfigurationError: bad centre, a radius ≤ 0, an unknown ``keep`` (the message lists
            "outside", "inside").
    """

    center: ArrayLike
    radius: float
    site: str = "tcp"
    keep: SphereKeep = "outside"
    n_rows: int = field(default=1, init=False)

    def __post_init__(self) -> None:
        owner = "Sphere"
        object.__setattr__(self, "center", _vector3(self.center, "center", owner))
        r = _number(self.radius, "radius", owner)
        if r <= 0.0:
            raise ConfigurationError(f"{owner}: radius must be > 0 m, got {self.radius!r}")
        object.__setattr__(self, "radius", r)
        if self.keep not in SPHERE_KEEPS:
            raise ConfigurationError(
                f"{owner}: keep must be one of {', '.join(SPHERE_KEEPS)}, got {self.keep!r}"
            )
        object.__setattr__(self, "site", _site(self.site, owner))

    def geometry(
        self, p: NDArray[np.float64], pdot: NDArray[np.float64], pdot_margin: float
    ) -> RowGeometry:
        d = p - self.center  # type: ignore[operator]
        dist = float(math.sqrt(d @ d))
        if dist < 1e-9:  # at the centre every direction is a normal: take one, curvature worst
            unit = np.array([1.0, 0.0, 0.0])
            dist = 1e-9
        else:
            unit = d / dist
        # ṗᵀ∇²(‖p − c‖)ṗ = ‖ṗ_⊥‖²/‖p − c‖ (ṗ_⊥: the part of ṗ along the sphere)
        perp = pdot - (unit @ pdot) * unit
        speed = float(math.sqrt(perp @ perp))
        if self.keep == "outside":  # φ = −‖p − c‖: −‖ṗ_⊥‖²/d ≤ 0, largest at the slowest ṗ_⊥
            low = max(0.0, speed - pdot_margin)
            return RowGeometry(np.array([-dist]), -unit[None, :], np.array([-low * low / dist]))
        high = speed + pdot_margin
        return RowGeometry(np.array([dist]), unit[None, :], np.array([high * high / dist]))

    def bound(self, times: ArrayLike) -> NDArray[np.float64]:
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        r = self.radius if self.keep == "inside" else -self.radius
        return np.full((1, t.size), r)

    def __repr__(self) -> str:
        return (
            f"Sphere(center={_plain(self.center)}, radius={self.radius!r}, site={self.site!r}, "
            f"keep={self.keep!r})"
        )


@dataclass(frozen=True, eq=False)
class Box(Constraint):
    """Keep the site inside the axis-aligned box ``lower ≤ p ≤ upper`` (m): one half-space row
    per finite side (±inf: no side).

    Raises:
        ConfigurationError: bounds that are not 3 numbers (NaN refused), lower ≥ upper on an
            axis, or no finite side at all.
    """

    lower: ArrayLike
    upper: ArrayLike
    site: str = "tcp"
    n_rows: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        owner = "Box"
        arrs = []
        for what, value in (("lower", self.lower), ("upper", self.upper)):
            try:
                a = np.array(value, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise ConfigurationError(
                    f"{owner}: {what} must be 3 numbers (m), got {value!r}"
                ) from None
            if a.shape != (3,) or np.isnan(a).any() or isinstance(value, str | bytes):
                raise ConfigurationError(f"{owner}: {what} must be 3 numbers (m), got {value!r}")
            a.flags.writeable = False
            arrs.append(a)
        lo, hi = arrs
        if (lo >= hi).any() or np.isposinf(lo).any() or np.isneginf(hi).any():
            raise ConfigurationError(f"{owner}: need lower < upper on every axis, got {lo}, {hi}")
        rows: list[tuple[NDArray[np.float64], float]] = []
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1.0
            if math.isfinite(hi[i]):
                rows.append((e, float(hi[i])))
            if math.isfinite(lo[i]):
                rows.append((-e, -float(lo[i])))
        if not rows:
            raise ConfigurationError(f"{owner}: at least one side must be finite")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "site", _site(self.site, owner))
        grad = np.array([r[0] for r in rows])
        grad.flags.writeable = False
        object.__setattr__(self, "_grad", grad)
        object.__setattr__(self, "_beta", np.array([r[1] for r in rows]))
        object.__setattr__(self, "n_rows", len(rows))

    def geometry(
        self, p: NDArray[np.float64], pdot: NDArray[np.float64], pdot_margin: float
    ) -> RowGeometry:
        g = self._grad  # type: ignore[attr-defined]
        return RowGeometry(g @ p, g, np.zeros(self.n_rows))

    def bound(self, times: ArrayLike) -> NDArray[np.float64]:
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        return np.repeat(self._beta[:, None], t.size, axis=1)  # type: ignore[attr-defined]

    def __repr__(self) -> str:
        return f"Box(lower={_plain(self.lower)}, upper={_plain(self.upper)}, site={self.site!r})"


TaskConstraint = HalfSpace | Sphere | Box
"""The task-space constraints of this module."""


def _plain(v: ArrayLike) -> tuple[float, ...]:
    """A vector as a tuple of plain floats rounded to 1e-6 (for the reprs)."""
    return tuple(float(x) for x in np.round(np.asarray(v, dtype=np.float64), 6))


def validate_constraints(constraints: object) -> tuple[Constraint, ...]:
    """A sequence of constraints as a tuple; anything else raises :class:`ConfigurationError`
    naming the valid types."""
    if isinstance(constraints, Constraint):
        return (constraints,)
    if isinstance(constraints, str | bytes) or not hasattr(constraints, "__iter__"):
        raise ConfigurationError(
            f"constraints must be a list of HalfSpace, Sphere or Box, got {constraints!r}"
        )
    out = tuple(constraints)
    for c in out:
        if not isinstance(c, Constraint):
            raise ConfigurationError(
                f"constraints must be HalfSpace, Sphere or Box (or a Constraint), got {c!r}"
            )
    return out

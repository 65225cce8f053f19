"""Barrier functions of the DHI-CBF (paper eq. 26) written as affine functions of the decision u.

``Γ_0 = Θ(y)`` is ``w_d - y`` for an upper bound and ``y - w_l`` for a lower one (eq. 5), one
constraint *row* per bound per joint. The recursion ``Γ_j = ΔΓ_{j-1} + α_j(Γ_{j-1})`` (eq. 26) is
evaluated on a short list of *nodes*: values of ``Γ_0`` at neighbouring samples (time axis) or
iterations (iteration axis), each an affine function ``a·u + b`` of the current input. Which
nodes exist and how Δ combines them is the *form*:

``"backward"`` (the reading that works, ``reading="predictive"``)
    nodes ``h(k+1), h(k), …, h(k+1-m)``; for ``j < m`` the state-based backward difference
    ``Γ_j(n) = (Γ_{j-1}(n) - Γ_{j-1}(n-1))/τ + α_j Γ_{j-1}(n)`` (known at step k from measured
    data) and the enforced ``Γ_m(k) = (Γ_{m-1}(k+1) - Γ_{m-1}(k))/τ + α_m Γ_{m-1}(k)``, where
    only ``h(k+1)`` depends on u(k). ``τ = dt`` (Δ is a rate; α in 1/s).
``"forward"`` (``reading="time"``, eq. 26 as printed)
    nodes ``h(k), h(k+1), …, h(k+m)``, ``Γ_j(n) = Γ_{j-1}(n+1) - Γ_{j-1}(n) + α_j Γ_{j-1}(n)``
    (``τ = 1``: α per sample).
``"iteration"`` (``reading="iteration"``, Definition 3 / eq. 7)
    nodes ``h_i(k+1), h_{i-1}(k+1), …, h_{i-m}(k+1)``,
    ``Γ_{j,i} = Γ_{j-1,i} - Γ_{j-1,i-1} + α_j Γ_{j-1,i-1}`` (the backward difference that is
    enforceable at iteration i).

Constant α make Γ_m a fixed linear combination of the nodes (:func:`node_coefficients`, built
once); a callable class-K α is linearised at the nominal input each step (first-order Taylor in
u, exact for constants).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from safety_filter.errors import ConfigurationError

__all__ = [
    "FORMS",
    "Alpha",
    "BrakingClassK",
    "BrakingCurve",
    "Form",
    "LinearCurve",
    "braking_alpha",
    "braking_inverse",
    "evaluate_affine",
    "node_coefficients",
    "normalize_alphas",
    "record_nodes",
]


Form = Literal["backward", "forward", "iteration"]
FORMS: tuple[str, ...] = ("backward", "forward", "iteration")


class BrakingClassK:
    """Braking-curve class-K function for the first order (rad/s of h in rad):
    ``α_1(h) = sqrt(2 a (h + h_0)) - sqrt(2 a h_0)`` for h ≥ 0 (odd for h < 0), with
    ``h_0 = a / (2 κ²)`` so that its slope at the bound is ``κ`` (``slope``, 1/s).

    Far from the bound α_1 ≈ sqrt(2 a h): on ``Γ_1 = ḣ + α_1(h) = 0`` the joint approaches on its
    stopping curve, and ``Γ_2 ≥ 0`` asks for a relative deceleration ``a·(1 - sqrt(h_0/(h +
    h_0))) ≤ a``: the QP stays feasible while ``a`` is below the deceleration the torque box gives,
    and braking starts only where it has to. Near the bound α_1 ≈ κ h: a finite slope (the plain
    sqrt has an infinite one, and with an input gain identified 1.6× too low it made the input
    chatter between ±0.2 N·m while riding the bound). The predictive reading enforces it exactly
    (``Γ_2`` is monotone in ``h(k+1)``, so ``Γ_2 ≥ 0`` is inverted in closed form).

    Args:
        fraction: ``a = fraction · a_avail`` with ``a_avail = b̂·|u_lim| − |ĉ|_max`` per joint and
            bound direction, from the identified data model, frozen for each iteration.
        floor: smallest deceleration used (rad/s²), also when ``a_avail`` is tiny.
        slope: κ, the slope of α_1 at the bound (1/s).
        deceleration: a fixed ``a`` (rad/s²) instead of the data-driven one (None = data-driven).
    """

    __slots__ = ("deceleration", "floor", "fraction", "slope")

    def __init__(
        self,
        fraction: float = 0.5,
        floor: float = 0.05,
        slope: float = 30.0,
        deceleration: float | None = None,
    ) -> None:
        for name, val in (("fraction", fraction), ("floor", floor), ("slope", slope)):
            if not (isinstance(val, int | float) and np.isfinite(val) and val > 0):
                raise ConfigurationError(f"BrakingClassK {name} must be a number > 0, got {val!r}")
        if fraction > 1:
            raise ConfigurationError(f"BrakingClassK fraction must be in (0, 1], got {fraction}")
        if deceleration is not None and not (
            isinstance(deceleration, int | float) and np.isfinite(deceleration) and deceleration > 0
        ):
            raise ConfigurationError(
                f"BrakingClassK deceleration must be None (data-driven) or > 0 rad/s², got "
                f"{deceleration!r}"
            )
        self.fraction, self.floor, self.slope = float(fraction), float(floor), float(slope)
        self.deceleration = None if deceleration is None else float(deceleration)

    def offset(self, a: NDArray[np.float64]) -> NDArray[np.float64]:
        """``h_0 = a / (2 κ²)`` (rad) for the deceleration a (rad/s²)."""
        return a / (2.0 * self.slope * self.slope)

    def __repr__(self) -> str:
        return (
            f"BrakingClassK(fraction={self.fraction}, floor={self.floor}, slope={self.slope}, "
            f"deceleration={self.deceleration})"
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, BrakingClassK) and repr(self) == repr(other)

    def __hash__(self) -> int:
        return hash(repr(self))


Alpha = float | Callable[[NDArray[np.float64]], NDArray[np.float64]] | BrakingClassK
"""A class-K function: a constant gain (``α(r) = c·r``), a vectorised callable, or (first order
of the predictive reading only) a :class:`BrakingClassK`."""


def braking_alpha(
    h: NDArray[np.float64], a: NDArray[np.float64], h0: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``sign(h)·(sqrt(2 a (|h| + h_0)) - sqrt(2 a h_0))`` (rad/s) for h, h_0 in rad, a in
    rad/s²."""
    return np.sign(h) * (np.sqrt(2.0 * a * (np.abs(h) + h0)) - np.sqrt(2.0 * a * h0))


def braking_inverse(
    q: NDArray[np.float64], a: NDArray[np.float64], h0: NDArray[np.float64], dt: float
) -> NDArray[np.float64]:
    """The h solving ``h/dt + braking_alpha(h) = q`` (the map is strictly increasing)."""
    qq = np.abs(q) + np.sqrt(2.0 * a * h0) + h0 / dt
    # s = sqrt(|h| + h_0) solves s²/dt + sqrt(2a) s = qq: the cancellation-free root
    s = 2.0 * qq / (np.sqrt(2.0 * a) + np.sqrt(2.0 * a + 4.0 * qq / dt))
    return np.sign(q) * (s * s - h0)


_FD_STEP = 1e-7  # finite-difference step (in Γ units) for the derivative of a callable α


def normalize_alphas(alpha: Alpha | Sequence[Alpha], order: int) -> tuple[Alpha, ...]:
    """Return ``order`` class-K functions from one value (repeated) or one per order.

    Raises:
        ConfigurationError: wrong order, wrong count, or a constant that is not positive/finite.
    """
    if not isinstance(order, int | np.integer) or order not in (1, 2, 3):
        raise ConfigurationError(f"order must be 1, 2 or 3, got {order!r}")
    if isinstance(alpha, str) or isinstance(alpha, BrakingClassK):
        raise ConfigurationError(
            f"alpha={alpha!r}: the braking class-K function is for the first order only; give "
            '("braking", α_2) or (BrakingClassK(...), α_2)'
        )
    if callable(alpha) or np.isscalar(alpha):
        alphas: list[Alpha] = [alpha] * order  # type: ignore[list-item]
    else:
        alphas = list(alpha)  # type: ignore[arg-type]
        if len(alphas) != order:
            raise ConfigurationError(
                f"alpha must be one class-K function or {order} of them (one per order), got "
                f"{len(alphas)}"
            )
    out: list[Alpha] = []
    for j, a in enumerate(alphas):
        if isinstance(a, str) and a == "braking":
            a = BrakingClassK()
        if isinstance(a, BrakingClassK):
            if j != 0 or order != 2:
                raise ConfigurationError(
                    "the braking class-K function is supported as α_1 of order 2 only "
                    f"(got it as α_{j + 1} with order={order})"
                )
            out.append(a)
            continue
        if callable(a):
            out.append(a)
            continue
        try:
            v = float(a)
        except (TypeError, ValueError):
            raise ConfigurationError(
                f'alpha entries must be positive numbers, callables, "braking" or '
                f"BrakingClassK (as α_1), got {a!r}"
            ) from None
        if not (np.isfinite(v) and v > 0.0):
            raise ConfigurationError(f"alpha constants must be finite and > 0, got {a!r}")
        out.append(v)
    return tuple(out)


def _steps(form: str, j: int, m: int, n_nodes: int) -> tuple[slice, slice, slice]:
    """(hi, lo, alpha-argument) node slices of ``Γ_j`` from ``Γ_{j-1}``."""
    length = n_nodes - j
    if form == "backward":
        if j < m:
            return slice(0, length), slice(1, length + 1), slice(0, length)
        return slice(0, 1), slice(1, 2), slice(1, 2)
    if form == "forward":
        return slice(1, length + 1), slice(0, length), slice(0, length)
    if form == "iteration":
        return slice(0, length), slice(1, length + 1), slice(1, length + 1)
    raise ConfigurationError(f"unknown barrier form {form!r}; valid forms: {', '.join(FORMS)}")


def record_nodes(form: str) -> int:
    """Index of the node at which ``Γ_0 … Γ_{m-1}`` are reported for step k."""
    return 1 if form == "backward" else 0


def _apply_alpha(
    alpha: Alpha, a: NDArray[np.float64], b: NDArray[np.float64], u_lin: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if not callable(alpha):
        return alpha * a, alpha * b
    # Linearise α(a·u + b) at u = u_lin: α(g0) + α'(g0)·a·(u - u_lin).
    g0 = b + a @ u_lin
    f0 = np.asarray(alpha(g0), dtype=np.float64)
    d = (np.asarray(alpha(g0 + _FD_STEP), dtype=np.float64) - f0) / _FD_STEP
    if not (np.isfinite(f0).all() and np.isfinite(d).all()):
        raise ConfigurationError("a callable alpha returned NaN/inf; it must be finite")
    da = d[..., None] * a
    return da, f0 - da @ u_lin


def evaluate_affine(
    form: str,
    alphas: Sequence[Alpha],
    tau: float,
    node_a: NDArray[np.float64],
    node_b: NDArray[np.float64],
    u_lin: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], list[tuple[NDArray[np.float64], ...]]]:
    """Evaluate the eq.-26 recursion on affine nodes.

    Args:
        form: "backward", "forward" or "iteration" (see the module docstring).
        alphas: the m class-K functions.
        tau: the Δ scale (dt in s for a rate, 1 for a per-sample difference).
        node_a: ``(N, R, n)`` u-coefficients of ``Γ_0`` at the N = m+1 nodes, R rows.
        node_b: ``(N, R)`` constant parts.
        u_lin: ``(n,)`` linearisation point of callable α (N·m).

    Returns:
        ``(A, b, levels)``: ``Γ_m = A @ u + b`` per row (``A`` is ``(R, n)``), and for
        ``j = 0 … m-1`` the affine pair of ``Γ_j`` at the record node.
    """
    m = len(alphas)
    n_nodes = node_a.shape[0]
    ga, gb = node_a, node_b
    rec = record_nodes(form)
    levels: list[tuple[NDArray[np.float64], ...]] = []
    for j in range(1, m + 1):
        levels.append((ga[rec], gb[rec]))
        hi, lo, al = _steps(form, j, m, n_nodes)
        aa, ab = _apply_alpha(alphas[j - 1], ga[al], gb[al], u_lin)
        ga = (ga[hi] - ga[lo]) / tau + aa
        gb = (gb[hi] - gb[lo]) / tau + ab
        if form == "backward" and j == m:
            rec = 0
    return ga[0], gb[0], levels


def node_coefficients(form: str, alphas: Sequence[float], tau: float) -> NDArray[np.float64]:
    """For constant α: the ``(m+1, m+1)`` matrix whose row j gives ``Γ_j`` (at the record node;
    the last row is the enforced ``Γ_m``) as a linear combination of the m+1 node values."""
    m = len(alphas)
    if any(callable(a) for a in alphas):
        raise ConfigurationError("node_coefficients needs constant alphas")
    n_nodes = m + 1
    eye = np.eye(n_nodes)[:, :, None]  # node p -> unit "u-coefficient" e_p
    a, _b, levels = evaluate_affine(
        form, alphas, tau, eye, np.zeros((n_nodes, n_nodes)), np.zeros(1)
    )
    rows = [lv[0][:, 0] for lv in levels] + [a[:, 0]]
    return np.array(rows)


class BrakingCurve(NamedTuple):
    """The braking α_1 of one row with its constants, on floats (the filter's per-step form).

    ``α_1(h) = sqrt(2a(h + h_0)) - sqrt(2a h_0)`` (h ≥ 0, odd for h < 0), ``h_0 = a/(2κ²)``.

    Attributes:
        a: deceleration (rad/s²) the curve plans with.
        h0: offset (rad), so that the slope at h = 0 is κ.
        two_a: 2a.
        c0: sqrt(2a h_0) = a/κ (rad/s).
        sqrt_two_a: sqrt(2a).
    """

    a: float
    h0: float
    two_a: float
    c0: float
    sqrt_two_a: float

    @classmethod
    def make(cls, a: float, slope: float) -> BrakingCurve:
        """The curve for deceleration ``a`` (rad/s², > 0) and slope ``slope`` (1/s) at the bound."""
        h0 = a / (2.0 * slope * slope)
        return cls(a, h0, 2.0 * a, math.sqrt(2.0 * a * h0), math.sqrt(2.0 * a))

    def alpha(self, h: float) -> float:
        """α_1(h) (rad/s) for h in rad."""
        if h >= 0.0:
            return math.sqrt(self.two_a * (h + self.h0)) - self.c0
        return self.c0 - math.sqrt(self.two_a * (self.h0 - h))

    def inverse(self, q: float, dt: float) -> float:
        """The h solving ``h/dt + α_1(h) = q`` (strictly increasing in h, so unique)."""
        qq = abs(q) + self.c0 + self.h0 / dt
        # s = sqrt(|h| + h_0) solves s²/dt + sqrt(2a)·s = qq: the cancellation-free root
        s = 2.0 * qq / (self.sqrt_two_a + math.sqrt(self.two_a + 4.0 * qq / dt))
        return s * s - self.h0 if q >= 0.0 else self.h0 - s * s


class LinearCurve(NamedTuple):
    """A constant class-K α_1 of one row, with :class:`BrakingCurve`'s per-step interface:
    ``α_1(h) = c·h`` (rad/s for h in rad, c in 1/s).

    Attributes:
        a: NaN (a constant gain plans no deceleration; kept so that both curves read alike).
        c: the gain (1/s).
    """

    a: float
    c: float

    @classmethod
    def make(cls, c: float) -> LinearCurve:
        """The linear class-K function of gain ``c`` (1/s, > 0)."""
        return cls(math.nan, c)

    def alpha(self, h: float) -> float:
        """α_1(h) = c·h (rad/s) for h in rad."""
        return self.c * h

    def inverse(self, q: float, dt: float) -> float:
        """The h solving ``h/dt + c·h = q``."""
        return q / (1.0 / dt + self.c)

"""Barrier functions of the DHI-CBF (paper eq. 26): the braking curve of the project's filter and
the node form of the paper's literal readings.

The filter's α_1 is the braking curve :class:`BrakingCurve`: ``α_1(h) = sqrt(2a(h + h_0)) −
sqrt(2a h_0)`` (h ≥ 0, odd for h < 0) with ``h_0 = a/(2κ²)``, so that its slope at the bound is
κ. Far from the bound α_1 ≈ sqrt(2 a h): on ``Γ_1 = ḣ + α_1(h) = 0`` the joint approaches on its
stopping curve, and ``Γ_2 ≥ 0`` asks for a deceleration ``a·(1 − sqrt(h_0/(h + h_0))) ≤ a``, so
braking starts only where it has to; near the bound α_1 ≈ κ h, a finite slope. Its evaluation
and inverse are the step's own (:func:`safety_filter.step.alpha`,
:func:`safety_filter.step.inverse`).

The paper's readings (:mod:`safety_filter.paper`) evaluate ``Γ_j = ΔΓ_{j-1} + α_j Γ_{j-1}``
(eq. 26, constant α) on a short list of *nodes*: values of ``Γ_0`` at neighbouring samples or
iterations, each affine in the current input. Which nodes exist and how Δ combines them is the
*form*:

``"forward"`` (``reading="time"``, eq. 26 as printed)
    nodes ``h(k), h(k+1), …, h(k+m)``, ``Γ_j(n) = Γ_{j-1}(n+1) − Γ_{j-1}(n) + α_j Γ_{j-1}(n)``
    (α per sample).
``"iteration"`` (``reading="iteration"``, Definition 3 / eq. 7)
    nodes ``h_i(k+1), h_{i-1}(k+1), …, h_{i-m}(k+1)``,
    ``Γ_{j,i} = Γ_{j-1,i} − Γ_{j-1,i-1} + α_j Γ_{j-1,i-1}`` (the backward difference that is
    enforceable at iteration i).

With constant α, Γ_m is a fixed linear combination of the nodes (:func:`node_coefficients`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from safety_filter.errors import ConfigurationError
from safety_filter.state import CURVE_BRAKING, Curve
from safety_filter.step import alpha, inverse

__all__ = ["FORMS", "BrakingCurve", "Form", "evaluate_affine", "node_coefficients"]

Form = Literal["forward", "iteration"]
FORMS: tuple[str, ...] = ("forward", "iteration")


def _steps(form: str, j: int, n_nodes: int) -> tuple[slice, slice, slice]:
    """(hi, lo, alpha-argument) node slices of ``Γ_j`` from ``Γ_{j-1}``."""
    length = n_nodes - j
    if form == "forward":
        return slice(1, length + 1), slice(0, length), slice(0, length)
    if form == "iteration":
        return slice(0, length), slice(1, length + 1), slice(1, length + 1)
    raise ConfigurationError(f"unknown barrier form {form!r}; valid forms: {', '.join(FORMS)}")


def evaluate_affine(
    form: str,
    alphas: Sequence[float],
    node_a: NDArray[np.float64],
    node_b: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], list[tuple[NDArray[np.float64], ...]]]:
    """Evaluate the eq.-26 recursion (Δ per sample or per iteration) on affine nodes.

    Args:
        form: "forward" or "iteration" (see the module docstring).
        alphas: the m constant class-K gains.
        node_a: ``(N, R, n)`` u-coefficients of ``Γ_0`` at the N = m+1 nodes, R rows.
        node_b: ``(N, R)`` constant parts.

    Returns:
        ``(A, b, levels)``: ``Γ_m = A @ u + b`` per row (``A`` is ``(R, n)``), and for
        ``j = 0 … m-1`` the affine pair of ``Γ_j`` at node 0.
    """
    n_nodes = node_a.shape[0]
    ga, gb = node_a, node_b
    levels: list[tuple[NDArray[np.float64], ...]] = []
    for j in range(1, len(alphas) + 1):
        levels.append((ga[0], gb[0]))
        hi, lo, al = _steps(form, j, n_nodes)
        a = alphas[j - 1]
        ga = ga[hi] - ga[lo] + a * ga[al]
        gb = gb[hi] - gb[lo] + a * gb[al]
    return ga[0], gb[0], levels


def node_coefficients(form: str, alphas: Sequence[float]) -> NDArray[np.float64]:
    """For constant α: the ``(m+1, m+1)`` matrix whose row j gives ``Γ_j`` (at node 0; the last
    row is the enforced ``Γ_m``) as a linear combination of the m+1 node values."""
    n_nodes = len(alphas) + 1
    eye = np.eye(n_nodes)[:, :, None]  # node p -> unit "u-coefficient" e_p
    a, _b, levels = evaluate_affine(form, alphas, eye, np.zeros((n_nodes, n_nodes)))
    rows = [lv[0][:, 0] for lv in levels] + [a[:, 0]]
    return np.array(rows)


class BrakingCurve(NamedTuple):
    """The braking α_1 of one row: its deceleration and the constants the step reads.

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

    def curve(self, ret: float = 1.0) -> Curve:
        """The step's :class:`~safety_filter.step.Curve`, with the return branch's factor."""
        return Curve(CURVE_BRAKING, self.h0, self.two_a, self.c0, self.sqrt_two_a, ret)

    def alpha(self, h: float) -> float:
        """α_1(h) (rad/s) for h in rad (:func:`safety_filter.step.alpha`)."""
        return alpha(self.curve(), h)

    def inverse(self, q: float, dt: float) -> float:
        """The h solving ``h/dt + α_1(h) = q`` (:func:`safety_filter.step.inverse`)."""
        return inverse(self.curve(), q, dt)

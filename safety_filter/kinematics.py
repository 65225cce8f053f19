"""What the task-space rows need from the arm's kinematics, without MuJoCo.

The filter knows the arm's geometry (it is known accurately) and nothing of its dynamics. Per
control step it calls a :class:`Kinematics` with the measured joint positions q (rad) and the
observer's joint velocities v (rad/s) and gets, for each constrained site,

* p (3,): the site position (m),
* J (3, n): the position Jacobian ∂p/∂q with respect to the n controlled joints (m/rad),
* J̇v (3,): the velocity-product part of the site acceleration (m/s²), so that
  ``p̈ = J a + J̇ v`` with a the joint acceleration, and J̇ itself (3, n).

and, once, :meth:`Kinematics.reach`: per controlled joint an upper bound of ‖∂p/∂q_j‖ over all
configurations (m/rad), which bounds how far the site can move while each joint stays in a box
(the filter holds task-space constraints through such a box before it has identified the arm).

:class:`FiniteDifferenceKinematics` turns a plain forward-kinematics callable ``q -> {site:
(p, J)}`` (the robot's own model, a URDF library) into one, with J̇v by a central difference of
J along v. :class:`panda_ilc_env.kinematics.MujocoKinematics` reads a MuJoCo model (this module
needs neither MuJoCo nor gymnasium).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.errors import ConfigurationError

__all__ = ["FiniteDifferenceKinematics", "Kinematics", "SitePoint"]


class SitePoint(NamedTuple):
    """One site's kinematics at (q, v).

    Attributes:
        p: position (m), (3,).
        jac: position Jacobian w.r.t. the controlled joints (m/rad), (3, n).
        jdot_v: J̇v (m/s²), (3,).
        jdot: J̇ (m/(rad·s)), (3, n): the time derivative of J along v (J̇v is quadratic in v,
            so its gradient in v is 2J̇).
    """

    p: NDArray[np.float64]
    jac: NDArray[np.float64]
    jdot_v: NDArray[np.float64]
    jdot: NDArray[np.float64]


@runtime_checkable
class Kinematics(Protocol):
    """The kinematics the task-space filter needs (see the module docstring).

    Attributes:
        sites: the names of the sites it can evaluate.
        n: number of controlled joints.
    """

    sites: tuple[str, ...]
    n: int

    def __call__(
        self, q: NDArray[np.float64], v: NDArray[np.float64], sites: Sequence[str]
    ) -> Mapping[str, SitePoint]:
        """p, J and J̇v of each named site at joint positions q (rad) and velocities v (rad/s)."""
        ...

    def reach(self, site: str) -> NDArray[np.float64]:
        """Per controlled joint, an upper bound of ‖∂p_site/∂q_j‖ over all configurations
        (m/rad), shape (n,)."""
        ...


class FiniteDifferenceKinematics:
    """A :class:`Kinematics` from a forward-kinematics callable.

    Args:
        fk: ``q -> {site: (p (3,), J (3, n))}`` for the controlled joints' positions q (rad).
        sites: the sites ``fk`` returns.
        n: number of controlled joints.
        reach: per site, the bound of ‖∂p/∂q_j‖ (m/rad, (n,)) over all configurations.
        step: the time step (s) of the central difference of J along v for J̇v.
    """

    def __init__(
        self,
        fk: Callable[[NDArray[np.float64]], Mapping[str, tuple[ArrayLike, ArrayLike]]],
        sites: Sequence[str],
        n: int,
        reach: Mapping[str, ArrayLike],
        step: float = 1e-4,
    ) -> None:
        if not callable(fk):
            raise ConfigurationError(f"fk must be a callable q -> {{site: (p, J)}}, got {fk!r}")
        self.sites = tuple(sites)
        self.n = int(n)
        missing = [s for s in self.sites if s not in reach]
        if missing:
            raise ConfigurationError(f"reach is missing the sites {missing}; sites: {self.sites}")
        self._reach = {
            s: np.asarray(reach[s], dtype=np.float64).reshape(self.n) for s in self.sites
        }
        self._fk = fk
        self.step = float(step)

    def __call__(
        self, q: NDArray[np.float64], v: NDArray[np.float64], sites: Sequence[str]
    ) -> dict[str, SitePoint]:
        here = self._fk(q)
        plus = self._fk(q + self.step * v)
        minus = self._fk(q - self.step * v)
        out = {}
        for s in sites:
            if s not in here:
                raise ConfigurationError(f"unknown site {s!r}; sites: {', '.join(self.sites)}")
            p, jac = (np.asarray(x, dtype=np.float64) for x in here[s])
            jd = (
                np.asarray(plus[s][1], dtype=np.float64) - np.asarray(minus[s][1], dtype=np.float64)
            ) / (2.0 * self.step)
            out[s] = SitePoint(p, jac, jd @ v, jd)
        return out

    def reach(self, site: str) -> NDArray[np.float64]:
        if site not in self._reach:
            raise ConfigurationError(f"unknown site {site!r}; sites: {', '.join(self.sites)}")
        return self._reach[site]

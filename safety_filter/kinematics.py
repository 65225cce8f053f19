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
J along v. :class:`MujocoKinematics` reads a MuJoCo model (MuJoCo is imported when one is built,
so this module needs neither MuJoCo nor gymnasium).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.errors import ConfigurationError

__all__ = ["FiniteDifferenceKinematics", "Kinematics", "MujocoKinematics", "SitePoint"]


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


class MujocoKinematics:
    """A :class:`Kinematics` from a MuJoCo model, on a private ``MjData``.

    Per call: the controlled joints at q (and v), the other joints at their holding pose (at
    rest), ``mj_kinematics``, ``mj_comPos`` and ``mj_comVel``, then ``mj_jacSite`` for J and
    ``mj_jacDot`` for J̇v. Only the geometry of the model is read: no mass, no inertia.

    Args:
        model: the ``mujoco.MjModel`` (read only; e.g. ``env.unwrapped.model``).
        joints: the controlled joints, as joint names or 0-based joint indices of the model.
        hold_qpos: the full ``qpos`` (nq,) the other joints are held at (rad); the model's
            ``qpos0`` when None.
        sites: the sites to serve (all the model's named sites when None).

    Raises:
        ConfigurationError: an unknown joint or site (the message lists the model's joints or
            sites), a joint that is not a hinge or a slide, a ``hold_qpos`` of the wrong size.
    """

    def __init__(
        self,
        model: object,
        joints: Sequence[str | int],
        hold_qpos: ArrayLike | None = None,
        sites: Sequence[str] | None = None,
    ) -> None:
        import mujoco  # only this class needs MuJoCo

        self._mj = mujoco
        m = model
        self.model = m
        names = [m.joint(i).name for i in range(m.njnt)]  # type: ignore[attr-defined]
        ids = []
        for j in joints:
            if isinstance(j, str):
                if j not in names:
                    raise ConfigurationError(f"unknown joint {j!r}; the model's joints: {names}")
                ids.append(names.index(j))
            elif (
                isinstance(j, int | np.integer) and not isinstance(j, bool) and 0 <= j < len(names)
            ):
                ids.append(int(j))
            else:
                raise ConfigurationError(
                    f"joint {j!r} is not a joint of the model; joints: {names}"
                )
        hinge, slide = mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE
        for i in ids:
            if int(m.jnt_type[i]) not in (int(hinge), int(slide)):  # type: ignore[attr-defined]
                raise ConfigurationError(f"joint {names[i]!r} is not a hinge or a slide joint")
        self.n = len(ids)
        self._jnt = np.array(ids, dtype=np.intp)
        self._qadr = m.jnt_qposadr[self._jnt].astype(np.intp)  # type: ignore[attr-defined]
        self._dof = m.jnt_dofadr[self._jnt].astype(np.intp)  # type: ignore[attr-defined]
        all_sites = tuple(m.site(i).name for i in range(m.nsite))  # type: ignore[attr-defined]
        if sites is None:
            self.sites = tuple(s for s in all_sites if s)
        else:
            unknown = [s for s in sites if s not in all_sites]
            if unknown:
                raise ConfigurationError(
                    f"unknown site(s) {unknown}; the model's sites: {', '.join(all_sites)}"
                )
            self.sites = tuple(sites)
        self._site_id = {s: all_sites.index(s) for s in self.sites}
        self._data = mujoco.MjData(m)
        if hold_qpos is None:
            hold = np.array(m.qpos0, dtype=np.float64)  # type: ignore[attr-defined]
        else:
            hold = np.array(hold_qpos, dtype=np.float64).reshape(-1)
            if hold.shape != (m.nq,):  # type: ignore[attr-defined]
                raise ConfigurationError(
                    f"hold_qpos must have the model's nq = {m.nq} entries, got {hold.shape}"  # type: ignore[attr-defined]
                )
        self._data.qpos[:] = hold
        self._data.qvel[:] = 0.0
        nv = m.nv  # type: ignore[attr-defined]
        self._jacp = np.zeros((3, nv))
        self._jdot = np.zeros((3, nv))
        self._reach = {s: self._reach_of(s) for s in self.sites}

    def _check_site(self, site: str) -> int:
        sid = self._site_id.get(site)
        if sid is None:
            raise ConfigurationError(f"unknown site {site!r}; sites: {', '.join(self.sites)}")
        return sid

    def __call__(
        self, q: NDArray[np.float64], v: NDArray[np.float64], sites: Sequence[str]
    ) -> dict[str, SitePoint]:
        mj, m, d = self._mj, self.model, self._data
        d.qpos[self._qadr] = q
        d.qvel[self._dof] = v
        mj.mj_kinematics(m, d)
        mj.mj_comPos(m, d)
        mj.mj_comVel(m, d)
        out = {}
        dof = self._dof
        for s in sites:
            sid = self._check_site(s)
            mj.mj_jacSite(m, d, self._jacp, None, sid)
            mj.mj_jacDot(m, d, self._jdot, None, d.site_xpos[sid], int(m.site_bodyid[sid]))
            jac = self._jacp[:, dof]
            jdot = self._jdot[:, dof]
            out[s] = SitePoint(d.site_xpos[sid].copy(), jac, jdot @ v, jdot)
        return out

    def reach(self, site: str) -> NDArray[np.float64]:
        return self._reach[site] if site in self._reach else self._reach_of(site)

    def _reach_of(self, site: str) -> NDArray[np.float64]:
        """‖∂p/∂q_j‖ ≤ ‖p − anchor_j‖ (hinge; 1 for a slide) ≤ the sum of the distances between
        the successive joint anchors from joint j to the site along the kinematic chain: each
        is fixed in one body, so the bound holds in every configuration."""
        mj, m = self._mj, self.model
        sid = self._check_site(site)
        d = mj.MjData(m)
        d.qpos[:] = self._data.qpos
        mj.mj_kinematics(m, d)
        # the joints on the chain from the site's body to the world, nearest first
        chain: list[int] = []
        body = int(m.site_bodyid[sid])  # type: ignore[attr-defined]
        while body > 0:
            start, count = int(m.body_jntadr[body]), int(m.body_jntnum[body])  # type: ignore[attr-defined]
            chain.extend(range(start + count - 1, start - 1, -1))
            body = int(m.body_parentid[body])  # type: ignore[attr-defined]
        point = np.array(d.site_xpos[sid])
        dist: dict[int, float] = {}
        total = 0.0
        for jid in chain:
            anchor = np.array(d.xanchor[jid])
            total += float(np.linalg.norm(point - anchor))
            point = anchor
            dist[jid] = total
        slide = mj.mjtJoint.mjJNT_SLIDE
        out = np.zeros(self.n)
        for k, jid in enumerate(self._jnt.tolist()):
            if jid in dist:
                out[k] = 1.0 if int(m.jnt_type[jid]) == int(slide) else dist[jid]  # type: ignore[attr-defined]
        return out

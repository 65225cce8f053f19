"""The arm's kinematics from its MuJoCo model, for the task-space filter
(:class:`safety_filter.kinematics.Kinematics`: q, v -> p, J, J̇v, J̇ per site).

Only the geometry of the model is read (no mass, no inertia): the filter knows the kinematics
and identifies the dynamics. See docs/method_task_space.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from panda_ilc_env.errors import InvalidOptionError

__all__ = ["MujocoKinematics", "SiteKinematics"]


class SiteKinematics(NamedTuple):
    """One site at (q, v) (the fields of :class:`safety_filter.kinematics.SitePoint`).

    Attributes:
        p: position (m), (3,).
        jac: position Jacobian w.r.t. the controlled joints (m/rad), (3, n).
        jdot_v: J̇v (m/s²), (3,).
        jdot: J̇ (m/(rad·s)), (3, n).
    """

    p: NDArray[np.float64]
    jac: NDArray[np.float64]
    jdot_v: NDArray[np.float64]
    jdot: NDArray[np.float64]


class MujocoKinematics:
    """A :class:`safety_filter.kinematics.Kinematics` from a MuJoCo model, on a private
    ``MjData``.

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
        InvalidOptionError: an unknown joint or site (the message lists the model's joints or
            sites), a joint that is not a hinge or a slide, a ``hold_qpos`` of the wrong size.
    """

    def __init__(
        self,
        model: object,
        joints: Sequence[str | int],
        hold_qpos: ArrayLike | None = None,
        sites: Sequence[str] | None = None,
    ) -> None:
        self._mj = mujoco
        m = model
        self.model = m
        names = [m.joint(i).name for i in range(m.njnt)]  # type: ignore[attr-defined]
        ids = []
        for j in joints:
            if isinstance(j, str):
                if j not in names:
                    raise InvalidOptionError(f"unknown joint {j!r}; the model's joints: {names}")
                ids.append(names.index(j))
            elif (
                isinstance(j, int | np.integer) and not isinstance(j, bool) and 0 <= j < len(names)
            ):
                ids.append(int(j))
            else:
                raise InvalidOptionError(
                    f"joint {j!r} is not a joint of the model; joints: {names}"
                )
        hinge, slide = mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE
        for i in ids:
            if int(m.jnt_type[i]) not in (int(hinge), int(slide)):  # type: ignore[attr-defined]
                raise InvalidOptionError(f"joint {names[i]!r} is not a hinge or a slide joint")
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
                raise InvalidOptionError(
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
                raise InvalidOptionError(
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
            raise InvalidOptionError(f"unknown site {site!r}; sites: {', '.join(self.sites)}")
        return sid

    def __call__(
        self, q: NDArray[np.float64], v: NDArray[np.float64], sites: Sequence[str]
    ) -> dict[str, SiteKinematics]:
        mj, d = self._mj, self._data
        m: Any = self.model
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
            out[s] = SiteKinematics(d.site_xpos[sid].copy(), jac, jdot @ v, jdot)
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

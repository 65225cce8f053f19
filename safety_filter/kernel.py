"""The compiled control step of :class:`~safety_filter.core.DHICBFFilter` (``backend="numba"``).

One call of :func:`step_kernel` per control step does what the reference does on Python floats:
the observer update of :meth:`safety_filter.model.DataDrivenModel.observe`, the barrier rows of
:meth:`~safety_filter.core.DHICBFFilter.filter`, :func:`~safety_filter.qp.project_interval` /
:func:`~safety_filter.qp.balance_rows`, the record's numbers and the model's record of the step.
The operations are the reference's, in the same order and without fast-math, so the two agree
to rounding (``tests/test_filter_fast.py`` checks every applied input and record field over whole
iterations with refits).

The less frequent work stays in Python and writes into the kernel's arrays where it runs:
observer re-tuning every 64 steps (:meth:`CompiledModel._tune`), identification (the model's
``_refit``, reading the record arrays), the plan (``DHICBFFilter._plan`` ->
:meth:`CompiledStep.plan`) and the iteration life cycle.

State layout (all float64 unless said):

* ``S`` ``(N_ROWS, n)``: per joint the observer state, margins, sensing statistics, histories,
  gains, box and braking-curve constants (row indices are the module constants below).
* ``iv`` int64 (the model's ``_I``): step counters, record capacity, delay, refit interval,
  the step's k and velocity flag (``I_*``), then the active flags of the last step.
* ``sent`` ``(n, d_max)``: the inputs sent, newest first.
* ``tables`` ``(4, T+1, n)``: envelope and backward slope of the upper bound, then of the lower.
* ``ry``, ``ru``: the flat record of outputs and inputs for identification.

Importing this module imports numba: use :mod:`safety_filter.backends` to check for it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
from numpy.typing import NDArray

# the package (and so the core) is loaded before this module: the core imports it on demand
from safety_filter.core import _STATUS, FilterRecord, _active
from safety_filter.model import DataDrivenModel
from safety_filter.qp import balance_rows, project_interval

if TYPE_CHECKING:
    from safety_filter.core import DHICBFFilter

__all__ = ["N_ROWS", "CompiledModel", "CompiledStep", "observe_kernel", "step_kernel"]

# rows of S
Q, V, A, MQ, MV, MY = 0, 1, 2, 3, 4, 5
MS, MSN, RES, EM, VS = 6, 7, 8, 9, 10
H0, H1, H2, VH0, VH1 = 11, 12, 13, 14, 15
B, BLO, BHI, UMIN, UMAX = 16, 17, 18, 19, 20
G = 21  # 10 rows: observer gains and margins, as DataDrivenModel._gain (7 or 10 entries)
CU = 31  # 4 rows: upper curve h0, 2a, c0, sqrt(2a)
CL = 35  # 4 rows: lower curve
XI, Y, VM = 39, 40, 41  # the step's inputs: nominal (N·m), position (rad), velocity (rad/s)
N_ROWS = 42
# entries of iv, then the 2n active flags of the last step
I_NOBS, I_NREC, I_RECCAP, I_DELAY, I_REFIT, I_K, I_HASVS = 0, 1, 2, 3, 4, 5, 6
N_INTS = 7
# entries of C
C_DT, C_DT2, C_A2, C_ALPHA2, C_CONF = 0, 1, 2, 3, 4


@numba.njit(cache=True, nogil=True)
def _alpha(h: float, h0: float, two_a: float, c0: float) -> float:  # pragma: no cover - jitted
    # BrakingCurve.alpha
    if h >= 0.0:
        return math.sqrt(two_a * (h + h0)) - c0
    return c0 - math.sqrt(two_a * (h0 - h))


@numba.njit(cache=True, nogil=True)
def _inverse(
    q: float, h0: float, two_a: float, c0: float, s2a: float, dt: float
) -> float:  # pragma: no cover - jitted
    # BrakingCurve.inverse
    qq = abs(q) + c0 + h0 / dt
    s = 2.0 * qq / (s2a + math.sqrt(two_a + 4.0 * qq / dt))
    return s * s - h0 if q >= 0.0 else h0 - s * s


# the QP's closed forms are the reference's own functions, compiled
_balance = numba.njit(cache=True, nogil=True)(balance_rows)
_project = numba.njit(cache=True, nogil=True)(project_interval)


@numba.njit(cache=True, nogil=True)
def observe_kernel(
    ys: NDArray[np.float64],
    vs: NDArray[np.float64],
    has_vs: bool,
    S: NDArray[np.float64],
    sent: NDArray[np.float64],
    iv: NDArray[np.int64],
    dt: float,
    confidence: float,
) -> None:  # pragma: no cover - jitted
    """DataDrivenModel.observe after its re-tune check: sensing, observer, margins."""
    n = S.shape[1]
    d = iv[I_DELAY]
    first = iv[I_NOBS] == 0
    if first:
        for j in range(n):
            S[Q, j] = ys[j]
            S[V, j] = vs[j] if has_vs else 0.0
            S[A, j] = 0.0
            S[H0, j] = ys[j]
            S[H1, j] = ys[j]
            S[H2, j] = ys[j]
            if has_vs:
                S[VH0, j] = vs[j]
                S[VH1, j] = vs[j]
    for j in range(n):
        y = ys[j]
        if not first:
            d3 = y - 3.0 * S[H0, j] + 3.0 * S[H1, j] - S[H2, j]
            msn = S[MSN, j]
            S[MS, j] += (d3 * d3 - S[MS, j]) / (msn + 1.0)
            if msn < 2000.0:
                S[MSN, j] = msn + 1.0
            st = y - S[H0, j]
            if st != 0.0:
                st = -st if st < 0.0 else st
                if S[RES, j] == 0.0 or st < S[RES, j]:
                    S[RES, j] = st
            S[H2, j] = S[H1, j]
            S[H1, j] = S[H0, j]
            S[H0, j] = y
            a_ = S[A, j] + S[B, j] * (sent[j, d] - sent[j, d + 1])
            v_ = S[V, j] + dt * a_
            q_ = S[Q, j] + dt * v_
            nu = y - q_
            ex = (nu if nu >= 0.0 else -nu) - S[G + 6, j]
            S[EM, j] += ((ex * ex if ex > 0.0 else 0.0) - S[EM, j]) * 0.005
            q_ += S[G, j] * nu
            v_ += S[G + 1, j] * nu
            a_ += S[G + 2, j] * nu
            if has_vs:
                vm = vs[j]
                d2 = vm - 2.0 * S[VH0, j] + S[VH1, j]
                S[VS, j] += (d2 * d2 - S[VS, j]) / (msn + 1.0)
                S[VH1, j] = S[VH0, j]
                S[VH0, j] = vm
                nv = vm - v_
                q_ += S[G + 7, j] * nv
                v_ += S[G + 8, j] * nv
                a_ += S[G + 9, j] * nv
            S[Q, j] = q_
            S[V, j] = v_
            S[A, j] = a_
        em = confidence * math.sqrt(S[EM, j])
        S[MQ, j] = S[G + 3, j] + em
        S[MV, j] = S[G + 4, j] + S[G + 1, j] * em
        S[MY, j] = S[G + 5, j] + em


@numba.njit(cache=True, nogil=True)
def step_kernel(
    S: NDArray[np.float64],
    sent: NDArray[np.float64],
    tables: NDArray[np.float64],
    R: NDArray[np.float64],
    iv: NDArray[np.int64],
    C: NDArray[np.float64],
    out: NDArray[np.float64],
) -> int:  # pragma: no cover - jitted
    """One control step (DHICBFFilter.filter after validation, model.observe and model.record).

    Reads the step k from ``iv[I_K]``, whether a velocity is given from ``iv[I_HASVS]`` and the
    inputs from the rows XI, Y, VM of ``S``; ``R`` (2, cap·n) is the record (outputs, inputs).
    Writes the record's numbers into ``out`` (9n: u, Ξ, u − Ξ, then Γ_0, Γ_1, Γ_2 with the upper
    row before the lower one) and the active rows into ``iv[N_INTS:]`` (2n). Returns
    ``4·(3·mask + worst) + 2·tune_due + refit_due`` where worst is the worst QP code
    (0 unconstrained, 1 a row binds, 2 infeasible), mask the active rows as bits (valid for
    2n ≤ 62), tune_due whether the observer is re-tuned before the next step (every 64 steps)
    and refit_due whether the model's partial identification is due after this step. (Few
    arguments: numba's dispatch costs about 0.1 µs per argument.)
    """
    n = S.shape[1]
    dt = C[C_DT]
    dt2 = C[C_DT2]
    a2 = C[C_A2]
    alpha2 = C[C_ALPHA2]
    k = iv[I_K]
    has_vs = iv[I_HASVS] != 0
    xi = S[XI]
    ys = S[Y]
    ry = R[0]
    ru = R[1]
    act = iv[N_INTS:]
    observe_kernel(ys, S[VM], has_vs, S, sent, iv, dt, C[C_CONF])
    d = iv[I_DELAY]
    last = tables.shape[1] - 1
    i0 = k + d if k + d < last else last
    i1 = i0 + 1 if i0 + 1 < last else last
    n2 = 2 * n
    n3 = 3 * n
    for i in range(9 * n):
        out[i] = math.nan
    for j in range(n):
        out[n + j] = xi[j]
        act[j] = 0
        act[n + j] = 0
    worst = 0
    mask = 0
    d_max = sent.shape[1]
    inf = math.inf
    for j in range(n):
        y = ys[j]
        mq = S[MQ, j]
        mv = S[MV, j]
        my = S[MY, j]
        blo = S[BLO, j]
        bhi = S[BHI, j]
        lo_u = -inf
        hi_u = inf
        o = n3 + j
        u_last = sent[j, 0]
        # upper row: the pipe replayed with each change's worst gain for this row
        e0 = tables[0, i0, j]
        has_up = e0 < inf
        room_u = hu = g1u = baseu = e1u = 0.0
        h0u = S[CU, j]
        tau = S[CU + 1, j]
        c0u = S[CU + 2, j]
        s2u = S[CU + 3, j]
        if has_up:
            qh = S[Q, j] + mq
            vh_ = S[V, j] + mv
            ah = S[A, j]
            upu = sent[j, d]
            if y + my > qh:
                qh = y + my
            for p in range(d - 1, -1, -1):
                dd = sent[j, p] - upu
                ah += (bhi if dd > 0.0 else blo) * dd
                vh_ += dt * ah
                qh += dt * vh_
                upu = sent[j, p]
            hu = e0 - qh
            g1u = tables[1, i0, j] - vh_ + _alpha(hu, h0u, tau, c0u)
            baseu = qh + dt * vh_ + dt2 * ah
            e1u = tables[0, i1, j]
            rec = a2 * g1u if (g1u > 0.0 or d > 1) else 0.0
            room_u = (e1u - _inverse(rec + hu / dt, h0u, tau, c0u, s2u, dt) - baseu) / dt2
            hi_u = u_last + (room_u / bhi if room_u >= 0.0 else room_u / blo)
            out[o] = hu
            out[o + n2] = g1u
        # lower row
        e0 = tables[2, i0, j]
        has_lo = e0 > -inf
        room_l = hl = g1l = basel = e1l = 0.0
        h0l = S[CL, j]
        tal = S[CL + 1, j]
        c0l = S[CL + 2, j]
        s2l = S[CL + 3, j]
        if has_lo:
            ql = S[Q, j] - mq
            vl = S[V, j] - mv
            al = S[A, j]
            upl = sent[j, d]
            if y - my < ql:
                ql = y - my
            for p in range(d - 1, -1, -1):
                dd = sent[j, p] - upl
                al += (blo if dd > 0.0 else bhi) * dd
                vl += dt * al
                ql += dt * vl
                upl = sent[j, p]
            hl = ql - e0
            g1l = vl - tables[3, i0, j] + _alpha(hl, h0l, tal, c0l)
            basel = ql + dt * vl + dt2 * al
            e1l = tables[2, i1, j]
            rec = a2 * g1l if (g1l > 0.0 or d > 1) else 0.0
            room_l = (basel - e1l - _inverse(rec + hl / dt, h0l, tal, c0l, s2l, dt)) / dt2
            lo_u = u_last + (-room_l / blo if room_l <= 0.0 else -room_l / bhi)
            out[o + n] = hl
            out[o + n2 + n] = g1l
        # QP
        x = xi[j]
        if lo_u > hi_u:
            split = _balance(u_last, room_u, room_l, blo, bhi)
            u, code = _project(x, lo_u, hi_u, S[UMIN, j], S[UMAX, j], split)
        else:
            u, code = _project(x, lo_u, hi_u, S[UMIN, j], S[UMAX, j])
        out[j] = u
        out[n2 + j] = u - x
        if code:
            if code > worst:
                worst = code
            crossed = code == 2 and lo_u > hi_u
            if u >= hi_u - 1e-12 or crossed:
                act[j] = 1
                if j < 31:
                    mask |= 1 << j
            if u <= lo_u + 1e-12 or crossed:
                act[n + j] = 1
                if n + j < 62:
                    mask |= 1 << (n + j)
        du = u - u_last
        if has_up:
            hn = e1u - baseu - dt2 * (bhi if du > 0.0 else blo) * du
            out[o + 2 * n2] = ((hn - hu) / dt + _alpha(hn, h0u, tau, c0u) - g1u) / dt + alpha2 * g1u
        if has_lo:
            hn = basel + dt2 * (blo if du > 0.0 else bhi) * du - e1l
            out[o + 2 * n2 + n] = (
                (hn - hl) / dt + _alpha(hn, h0l, tal, c0l) - g1l
            ) / dt + alpha2 * g1l
        for p in range(d_max - 1, 0, -1):
            sent[j, p] = sent[j, p - 1]
        sent[j, 0] = u
    # the model's record of the step (DataDrivenModel.record without the refit)
    i = iv[I_NREC]
    if i + 1 < iv[I_RECCAP]:
        for j in range(n):
            ry[i * n + j] = ys[j]
            ru[i * n + j] = out[j]
        iv[I_NREC] = i + 1
    nobs = iv[I_NOBS] + 1
    iv[I_NOBS] = nobs
    every = iv[I_REFIT]
    due = 1 if every > 0 and nobs % every == 0 else 0
    tune = 2 if (nobs & 63) == 0 else 0
    return 4 * (3 * mask + worst) + tune + due


class _Row:
    """An attribute stored in a row of the model's state block ``_S``: a list snapshot (the
    public JointModel lists) or the row itself (private statistics, read and written in place
    by the model's Python methods)."""

    __slots__ = ("as_list", "row")

    def __init__(self, row: int, as_list: bool) -> None:
        self.row, self.as_list = row, as_list

    def __get__(self, obj: Any, objtype: Any = None) -> Any:
        if obj is None:
            return self
        r = obj._S[self.row]
        return r.tolist() if self.as_list else r

    def __set__(self, obj: Any, value: Any) -> None:
        obj._S[self.row] = value


class _Int:
    """An integer counter of the model stored in ``_I`` (the kernel advances it)."""

    __slots__ = ("index",)

    def __init__(self, index: int) -> None:
        self.index = index

    def __get__(self, obj: Any, objtype: Any = None) -> Any:
        if obj is None:
            return self
        return int(obj._I[self.index])

    def __set__(self, obj: Any, value: int) -> None:
        obj._I[self.index] = value


class CompiledModel(DataDrivenModel):
    """:class:`~safety_filter.model.DataDrivenModel` with its per-step state in flat arrays.

    Same arguments and behaviour; :meth:`observe` runs :func:`observe_kernel`. The public lists
    ``q, v, a, margin_q, margin_v, margin_y`` are read from the arrays on every access (always
    current; a snapshot: assign the whole list to change them, ``model.q[j] = x`` changes a
    copy). ``b, b_low, b_high, c_max, c_min, identified`` stay Python lists (identification
    writes them); the kernel reads them at each plan (:meth:`CompiledStep.plan`), i.e. at the
    start of an iteration and after every identification that changed them.
    """

    q = _Row(Q, True)
    v = _Row(V, True)
    a = _Row(A, True)
    margin_q = _Row(MQ, True)
    margin_v = _Row(MV, True)
    margin_y = _Row(MY, True)
    _ms = _Row(MS, False)
    _ms_n = _Row(MSN, False)
    _res = _Row(RES, False)
    _em = _Row(EM, False)
    _vs = _Row(VS, False)
    _nobs = _Int(I_NOBS)
    _n_rec = _Int(I_NREC)
    _rec_cap = _Int(I_RECCAP)

    def __init__(self, n: int, dt: float, **kwargs: Any) -> None:
        self._S = np.zeros((N_ROWS, n))
        self._I = np.zeros(N_INTS + 2 * n, dtype=np.int64)
        self._R = np.zeros((2, 0))
        self._ry, self._ru = self._R  # type: ignore[assignment]
        super().__init__(n, dt, **kwargs)
        self.sync_gains()

    def start_iteration(self, record_length: int) -> None:
        """Begin an iteration; the record arrays are reused while the horizon is the same."""
        cap = self._rec_cap
        super().start_iteration(record_length)
        if self._rec_cap != cap:  # the base class made lists: the kernel writes into arrays
            self._R = np.full((2, self._rec_cap * self.n), math.nan)
        self._ry, self._ru = self._R  # type: ignore[assignment]  # views, read by slice
        # the histories restart with the iteration, as the base class's lists do (the first
        # step overwrites the position history, but the velocity one only when a velocity comes)
        self._S[H0 : VH1 + 1] = 0.0
        # the kernel reads the delay and the refit interval from _I (0: no refit this iteration)
        self._I[I_DELAY] = self.delay
        self._I[I_REFIT] = self.refit_interval if self.identify and self._refit_in_iteration else 0

    def observe(self, ys: list[float], vs: list[float] | None, sent: list[list[float]]) -> None:
        """DataDrivenModel.observe through the kernel (``sent`` as in the protocol)."""
        has_vs = vs is not None
        nobs = self._nobs
        if nobs == 0 or (nobs & 63) == 0 or self._gain_vel != has_vs:
            self._tune(has_vs)
        self._I[I_DELAY] = self.delay
        self.sync_gains()
        observe_kernel(
            np.array(ys, dtype=np.float64),
            np.array(vs if has_vs else ys, dtype=np.float64),
            has_vs,
            self._S,
            np.array(sent, dtype=np.float64),
            self._I,
            self.dt,
            self.confidence,
        )

    def _tune(self, with_velocity: bool) -> None:
        super()._tune(with_velocity)
        S = self._S
        for j, row in enumerate(self._gain):
            S[G : G + len(row), j] = row

    def sync_gains(self) -> None:
        """Copy the gain point estimate and interval (rad/s² per N·m) into the kernel's state."""
        S = self._S
        S[B], S[BLO], S[BHI] = self.b, self.b_low, self.b_high


class CompiledStep:
    """The numba backend of one :class:`~safety_filter.core.DHICBFFilter`: its arrays and the
    per-step call (the core calls :meth:`start`, :meth:`plan` and :meth:`step`)."""

    def __init__(self, core: DHICBFFilter) -> None:
        model = core.model
        if not isinstance(model, CompiledModel):
            raise TypeError("the numba backend needs a CompiledModel")
        self.model = model
        n = core.n
        self.n = n
        S = model._S
        S[UMIN], S[UMAX] = core.u_min, core.u_max
        alpha2 = core.alpha2
        self._C = np.array(
            [core.dt, core.dt * core.dt, 1.0 - alpha2 * core.dt, alpha2, model.confidence]
        )
        self._sent = np.zeros((n, 2))
        self._tables = np.zeros((4, 1, n))
        self._masks: dict[int, NDArray[np.bool_]] = {}
        self._tune_next = True
        self._new = tuple.__new__  # the record without NamedTuple.__new__'s Python frame

    def start(self, d_max: int) -> None:
        """A new iteration: an empty pipe of ``d_max`` sent inputs per joint."""
        self._sent = np.zeros((self.n, d_max))
        self._tune_next = True  # the model's step count is back at 0

    def plan(
        self,
        e_up: NDArray[np.float64] | None,
        s_up: NDArray[np.float64] | None,
        e_lo: NDArray[np.float64] | None,
        s_lo: NDArray[np.float64] | None,
        curves: list[list[Any]],
    ) -> None:
        """The plan's tables ((T+1, n) envelopes and slopes, rad and rad/s; None: unchanged),
        its braking curves and the model's gain interval."""
        if e_up is not None:
            assert s_up is not None and e_lo is not None and s_lo is not None
            t = self._tables
            if t.shape[1] != e_up.shape[0]:  # else the buffer is reused
                t = self._tables = np.empty((4, e_up.shape[0], self.n))
            t[0], t[1], t[2], t[3] = e_up, s_up, e_lo, s_lo
        S = self.model._S
        for row, base in ((0, CU), (1, CL)):
            for j, c in enumerate(curves[row]):
                S[base, j], S[base + 1, j], S[base + 2, j], S[base + 3, j] = (
                    c.h0,
                    c.two_a,
                    c.c0,
                    c.sqrt_two_a,
                )
        self.model.sync_gains()
        self.model._I[I_DELAY] = self.model.delay

    def prepare(self, has_vs: bool) -> tuple[NDArray[Any], ...]:
        """Before the next :func:`step_kernel` call: re-tune the observer when due; the
        kernel's arrays ``(S, sent, tables, R, iv, C)`` as they are now (a re-plan may replace
        the tables)."""
        model = self.model
        if self._tune_next or model._gain_vel != has_vs:  # DataDrivenModel.observe's test
            model._tune(has_vs)
        model._I[I_HASVS] = has_vs
        return model._S, self._sent, self._tables, model._R, model._I, self._C

    def absorb(self, core: DHICBFFilter, code: int) -> None:
        """After a :func:`step_kernel` call that returned ``code``: the refit (and re-plan) it
        asks for and whether the next step re-tunes (``code < 0``: no step ran)."""
        if code < 0:
            return
        if code & 1 and self.model._refit(partial=True):
            core._plan()
        self._tune_next = code & 2 != 0

    def step(
        self,
        core: DHICBFFilter,
        k: int,
        xi: list[float],
        ys: list[float],
        vs: list[float] | None,
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """One control step on validated inputs; the core's filter() returns its result."""
        has_vs = vs is not None
        S, sent, tables, R, iv, C = self.prepare(has_vs)
        S[XI] = xi
        S[Y] = ys
        if has_vs:
            S[VM] = vs
        iv[I_K] = k
        n = self.n
        flat = np.empty(9 * n)
        code = step_kernel(S, sent, tables, R, iv, C, flat)
        self.absorb(core, code)
        if (code >> 2) % 3 == 2:
            core.infeasible_steps += 1
        rec = self.record(flat, code)
        return rec.applied, rec

    def record(self, flat: NDArray[np.float64], code: int) -> FilterRecord:
        """The record of the step whose flat output is ``flat`` and whose code is ``code``
        (read the model's active flags before the next step overwrites them)."""
        n = self.n
        iv = self.model._I
        code >>= 2
        worst = code % 3
        if 2 * n <= 62:
            mask = code // 3
            active = self._masks.get(mask)
            if active is None:
                active = _active((iv[N_INTS:] != 0).tolist(), n)
                if len(self._masks) < 4096:
                    self._masks[mask] = active
        else:
            active = _active((iv[N_INTS:] != 0).tolist(), n)
        applied = flat[:n]
        n2 = 2 * n
        rec = self._new(
            FilterRecord,
            (
                flat[n:n2],
                applied,
                flat[n2 : 3 * n],
                flat[3 * n :].reshape(3, 2, n),
                active,
                _STATUS[worst],
                worst == 2,
                "exact",
            ),
        )
        return rec

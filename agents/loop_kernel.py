"""The compiled control loop (:mod:`agents.loop`): agent law, filter step, env step and
``mj_step`` for many control steps in one call (the optional extra ``[fast]``).

:func:`run_steps` only composes the components' own steps, by name: the law
(:func:`agents.law.law_input`), the filter (:func:`safety_filter.step.filter_step`), the env
(:func:`panda_ilc_env.steps.apply_input`, :func:`~panda_ilc_env.steps.record_sample`), each
written once and run as written by the components' Python ``step``/``act``; here they are
compiled with it (:func:`safety_filter.compilation.compiled`). Between the input and the sample
it calls MuJoCo's C ``mj_step`` (:func:`panda_ilc_env.physics.physics_step`).

It returns to Python when the loop reaches ``stop`` or a component needs Python: the filter
asks for a refit or an observer re-tune, the first step (MuJoCo's warning counters are read in
Python), a divergence (MuJoCo reset its time), or a non-finite input without a filter.

The same loop runs the paper's readings as printed (:mod:`safety_filter.paper`): compiled with
its filter step bound to :func:`_paper_filtered`, over :class:`PaperFilterArgs`
(:data:`run_steps_paper`, a variant of the one :func:`run_steps`,
:func:`safety_filter.compilation.compiled` with ``bind``), and the default filter on the
privileged oracle, whose read of the live MuJoCo state runs before each step
(:data:`run_steps_oracle`).

Importing this module imports numba (through :mod:`panda_ilc_env.physics`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.law import FeedbackLaw, law_input
from panda_ilc_env.physics import Physics, physics_step
from panda_ilc_env.stage import EnvArrays
from panda_ilc_env.steps import apply_input, finite, record_sample
from safety_filter.comparators import OracleArrays
from safety_filter.compilation import compiled
from safety_filter.oracle_step import oracle_read
from safety_filter.paper_step import PaperArrays, paper_step
from safety_filter.state import COUNTERS, StepTables, config_of, joint_views, output_views
from safety_filter.step import filter_step

__all__ = [
    "EXITS",
    "Exits",
    "FilterArgs",
    "LoopExit",
    "OracleFilterArgs",
    "PaperFilterArgs",
    "TraceArrays",
    "run_steps",
    "run_steps_compiled",
    "run_steps_oracle",
    "run_steps_paper",
]


class Exits(NamedTuple):
    """Why :func:`run_steps` returned."""

    stop: int
    """Reached ``stop`` (sample ``stop`` recorded)."""
    filter: int
    """The filter asks for Python (refit / re-tune) after the returned step; its sample is not
    recorded yet."""
    first: int
    """After the first step, before its sample (the caller reads MuJoCo's warning counters)."""
    diverged: int
    """MuJoCo reset itself in the step (its time jumped); the sample is not recorded."""
    nonfinite: int
    """The step's input is not finite (no filter); nothing was applied."""


EXITS = Exits(0, 1, 2, 3, 4)


class FilterArgs(NamedTuple):
    """The filter's part of the loop: its step's arrays (:meth:`safety_filter.model.StepArrays
    .arrays`), where it reads q and q̇ in the observation, and its output buffers."""

    enabled: bool
    measured_velocity: bool
    q_columns: NDArray[np.intp]
    qd_columns: NDArray[np.intp]
    block: NDArray[np.float64]
    counters: NDArray[np.int64]
    sent: NDArray[np.float64]
    tables: StepTables
    record: NDArray[np.float64]
    config: NDArray[np.float64]
    flat: NDArray[np.float64]
    """9n: the last step's record numbers (:class:`safety_filter.step.StepOutput`)."""
    active: NDArray[np.bool_]
    """(2, n) the last step's active rows."""


class PaperFilterArgs(NamedTuple):
    """The paper's readings' part of the loop (:data:`run_steps_paper`): the step's arrays
    (:class:`safety_filter.paper_step.PaperArrays`) and where it reads q in the observation;
    ``flat`` and ``active`` are the arrays' outputs (named as :class:`FilterArgs` names them)."""

    enabled: bool
    q_columns: NDArray[np.intp]
    arrays: PaperArrays
    flat: NDArray[np.float64]
    active: NDArray[np.bool_]


class OracleFilterArgs(NamedTuple):
    """The default filter on the privileged oracle (:data:`run_steps_oracle`): the filter's
    arguments and the oracle's read (:class:`safety_filter.comparators.OracleArrays`), run
    before each step; ``flat`` and ``active`` are the filter's."""

    enabled: bool
    base: FilterArgs
    oracle: OracleArrays
    flat: NDArray[np.float64]
    active: NDArray[np.bool_]


class TraceArrays(NamedTuple):
    """:class:`agents.loop.IterationTrace`'s arrays (rows of shape (1, ...) when none is kept)."""

    enabled: bool
    nominal: NDArray[np.float64]
    correction: NDArray[np.float64]
    active: NDArray[np.bool_]
    fallback: NDArray[np.bool_]


class LoopExit(NamedTuple):
    """What :func:`run_steps` returns."""

    k: int
    """The next step."""
    reason: int
    """One of :data:`EXITS`."""
    worst: int
    """The filter's worst QP code of the last step (-1: no filter step ran)."""
    tune_due: bool
    """The filter's observer is re-tuned before its next step."""
    refit_due: bool
    """The filter's identification is due."""
    changed: bool
    """The filter saw its plant change (its model widens)."""
    infeasible: int
    """Filter steps with the max-min fallback in this call."""
    excess: float
    """The last step's excess over the box (N·m)."""


def _filtered(
    filt: FilterArgs, row: NDArray[np.float32], u_nom: NDArray[np.float64], k: int
) -> Any:
    """The filter's step on the law's input ``u_nom`` and the measurement in ``row``."""
    st = joint_views(filt.block)
    for j in range(u_nom.shape[0]):
        st.nominal[j] = u_nom[j]
        st.position[j] = np.float64(row[filt.q_columns[j]])
        if filt.measured_velocity:
            st.velocity[j] = np.float64(row[filt.qd_columns[j]])
    filt.counters[COUNTERS.step] = k
    return filter_step(
        st, filt.counters, filt.sent, filt.tables, filt.record, config_of(filt.config),
        output_views(filt.flat, filt.active),
    )  # fmt: skip


def _paper_filtered(
    filt: PaperFilterArgs, row: NDArray[np.float32], u_nom: NDArray[np.float64], k: int
) -> tuple[int, bool, bool, bool]:
    """The paper's step on the law's input and the measured positions in ``row`` (nothing to
    re-tune or refit within an iteration)."""
    ar = filt.arrays
    for j in range(u_nom.shape[0]):
        ar.nominal[j] = u_nom[j]
        ar.position[j] = np.float64(row[filt.q_columns[j]])
    return paper_step(ar, k), False, False, False


def _oracle_filtered(
    filt: OracleFilterArgs, row: NDArray[np.float32], u_nom: NDArray[np.float64], k: int
) -> Any:
    """The oracle's read of the live state, then the filter's step."""
    base = filt.base
    oracle_read(filt.oracle, joint_views(base.block), base.sent)
    return _filtered(base, row, u_nom, k)


def run_steps(
    k: int,
    stop: int,
    pending: bool,
    sim: Physics,
    env: EnvArrays,
    law: FeedbackLaw,
    filt: FilterArgs,
    trace: TraceArrays,
    u_nom: NDArray[np.float64],
) -> LoopExit:  # pragma: no cover - compiled only
    """Control steps ``k, k+1, ...`` up to ``stop``. ``pending``: sample k is not recorded yet
    (the physics of step k - 1 ran). ``u_nom`` (n,) is scratch for the law's input."""
    n = u_nom.shape[0]
    infeasible = 0
    worst, tune_due, refit_due, changed = -1, False, False, False
    excess = 0.0
    reason = EXITS.stop
    while True:
        if pending:
            record_sample(env, k)
            pending = False
        if k >= stop:
            reason = EXITS.stop
            break
        row = env.observation[k]
        law_input(law, row, k, u_nom)
        if filt.enabled:
            res = _filtered(filt, row, u_nom, k)
            worst, tune_due, refit_due, changed = res
            if worst == 2:
                infeasible += 1
            u = filt.flat[:n]
            if trace.enabled:
                on = False
                for r in range(2):
                    for j in range(n):
                        if filt.active[r, j]:
                            on = True
                trace.active[k] = on
                trace.fallback[k] = worst == 2
                for j in range(n):
                    trace.correction[k, j] = filt.flat[2 * n + j]
        else:
            if not finite(u_nom):
                reason = EXITS.nonfinite
                break
            u = u_nom
        if trace.enabled:
            for j in range(n):
                trace.nominal[k, j] = u_nom[j]
        excess = apply_input(env, k, u)
        k += 1
        if physics_step(sim, k):
            reason = EXITS.diverged
            break
        pending = True
        if k == 1:
            reason = EXITS.first
            break
        if filt.enabled and (tune_due or refit_due or changed):
            reason = EXITS.filter
            break
    return LoopExit(k, reason, worst, tune_due, refit_due, changed, infeasible, excess)


run_steps_compiled = compiled(run_steps)
"""numba's compilation of :func:`run_steps` (and of every step it composes)."""

run_steps_paper = compiled(run_steps, bind={"_filtered": _paper_filtered})
""":func:`run_steps` compiled with the paper's step (:func:`_paper_filtered`, over
:class:`PaperFilterArgs`) in place of the default filter's."""

run_steps_oracle = compiled(run_steps, bind={"_filtered": _oracle_filtered})
""":func:`run_steps` compiled with the oracle's read before the default filter's step
(:func:`_oracle_filtered`, over :class:`OracleFilterArgs`)."""

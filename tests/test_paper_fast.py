"""The paper's readings as printed on the fast path: one step (safety_filter.paper_step) run as
written and compiled, bit for bit; in the fused loop, bit for bit with the Python loop; and the
same numbers as the earlier numpy implementation of PaperFilter (recorded before it was
replaced)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env
from agents.base import run_iteration
from agents.loop import IterationTrace, loop_backend
from agents.mfipc import MFIPCAgent
from safety_filter.paper import PaperFilter, PaperFilterFactory
from safety_filter.wrapper import SafetyFilterWrapper

numba = pytest.importorskip("numba", reason="the compiled step needs the extra panda-ilc[fast]")

CASES = [(r, m) for r in ("time", "iteration") for m in (1, 2, 3)]

# The earlier PaperFilter (numpy, tensordot; commit 478dae0) on the runs below: sum of the
# applied inputs, of their squares, of the finite Γ records, active rows, fallback steps.
OLD_SYNTHETIC = {
    ("time", 1): [-16.189038439349968, 155.1171308069784, 145.95673131443735, 50, 1],
    ("time", 2): [35.82934815109018, 174.42244708386832, 149.09085821865102, 137, 66],
    ("time", 3): [-22.1804033608109, 154.8361661872897, 178.59878084259898, 148, 56],
    ("iteration", 1): [-11.16681570762698, 171.27949978898863, 148.94628186168174, 20, 0],
    ("iteration", 2): [-32.805771195883636, 115.59908154927986, 172.72468180215367, 109, 0],
    ("iteration", 3): [-41.59825676433667, 101.14399382277092, 189.88796075152737, 175, 40],
}
# ... and per iteration of MFIPC on conflict_at_start (0.5 s): sum of the nominal actions, of
# the corrections, active steps, the iteration's rmse.
OLD_LOOP = {
    "time": [
        [55.26382790656157, 1.234776930369405, 49, 0.0005665958729938164],
        [45.96910912300147, 14.451217630373312, 250, 0.0005595285155106636],
        [40.12180912846661, 25.918726984599758, 322, 0.0004098576130851651],
    ],
    "iteration": [
        [275.52541344310004, -273.67641582501585, 499, 0.005494038586279684],
        [311.05052162888126, -307.347579878746, 500, 0.0054894623406720215],
        [241.1511641161273, -235.59640069277026, 500, 0.005484890807521247],
    ],
    "il-cbf": [
        [275.40928528001757, -270.13027217996364, 498, 0.0054855766103958405],
        [311.0452736984865, -300.4952183284121, 500, 0.005472560917481217],
        [242.65610311836082, -226.8475219119852, 500, 0.005454844028526237],
    ],
}
FACTORY_KW: dict[str, dict[str, Any]] = {
    "time": {"reading": "time"},
    "iteration": {"reading": "iteration"},
    "il-cbf": {"il_cbf": True},
}


def _synthetic(reading: str, order: int, backend: str, n: int = 2, iterations: int = 3) -> Any:
    """Three iterations of 40 steps on a toy plant whose output moves with the input; random
    nominal inputs and measurement noise (seeded): rows bind, and the max-min fallback runs."""
    rng = np.random.default_rng(0)
    f = PaperFilter(n, 1e-3, -np.ones(n), np.ones(n), reading=reading, order=order, backend=backend)
    horizon = 40
    t = np.linspace(0, 1, horizon + 1)[:, None]
    up = 0.3 + 0.05 * np.sin(7 * t) + np.zeros((1, n))
    lo = np.full((horizon + 1, n), -0.3)
    if n > 1:
        lo[:, 1] = -np.inf
    recs = []
    for i in range(iterations):
        f.start_iteration(up, lo)
        y = np.zeros(n)
        for k in range(horizon):
            u, rec = f.filter(k, rng.normal(size=n) * 2, y + rng.normal(size=n) * 0.01)
            recs.append(rec)
            y = y + 0.015 * u + 0.004 * i
        f.end_iteration()
    return f, recs


def _digest(f: PaperFilter, recs: list[Any]) -> list[float]:
    app = np.array([r.applied for r in recs])
    gam = np.array([r.gammas for r in recs])
    return [
        float(app.sum()),
        float((app**2).sum()),
        float(np.nansum(gam)),
        int(sum(r.active.sum() for r in recs)),
        int(f.infeasible_steps),
    ]


@pytest.mark.parametrize(("reading", "order"), CASES)
def test_the_compiled_step_is_the_python_step_bit_for_bit(reading: str, order: int) -> None:
    fp, rp = _synthetic(reading, order, "python")
    fn, rn = _synthetic(reading, order, "numba")
    assert (fp.backend, fn.backend) == ("python", "numba")
    assert len(rp) == len(rn)
    for a, b in zip(rp, rn, strict=True):
        for x, y in zip(a, b, strict=True):
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
            else:
                assert x == y
    assert fp.infeasible_steps == fn.infeasible_steps
    mp, mn = fp.iteration_model, fn.iteration_model
    assert mp is not None and mn is not None and mp.y_prev is not None
    np.testing.assert_array_equal(mp.y_prev, mn.y_prev)
    np.testing.assert_array_equal(mp.ppd.psi, mn.ppd.psi)
    assert any(r.fallback for r in rp) or reading == "iteration"
    assert any(r.active.any() for r in rp)


@pytest.mark.parametrize(("reading", "order"), CASES)
def test_the_step_gives_the_earlier_implementations_numbers(reading: str, order: int) -> None:
    f, recs = _synthetic(reading, order, "python")
    got = _digest(f, recs)
    want = OLD_SYNTHETIC[(reading, order)]
    assert got[3:] == want[3:]
    # the sums over nodes run in node order; the earlier tensordot left them to BLAS (bit for
    # bit for orders 1 and 2, rounding-level for order 3)
    assert got[:3] == pytest.approx(want[:3], rel=1e-12)
    if order < 3:
        assert got[:2] == want[:2]


def _loop_run(name: str, backend: str) -> tuple[Any, list[Any]]:
    env = SafetyFilterWrapper(
        gym.make(panda_ilc_env.ENV_ID, scenario="conflict_at_start", duration=0.5),
        PaperFilterFactory(**FACTORY_KW[name], backend=backend),
    )
    agent = MFIPCAgent(env)
    assert loop_backend(env, agent).backend == backend
    out = []
    for i in range(3):
        tr = IterationTrace(500, 1)
        m = run_iteration(env, agent, seed=0 if i == 0 else None, backend=backend, trace=tr)
        out.append((m, tr))
    return env, out


@pytest.mark.parametrize("name", sorted(OLD_LOOP))
def test_the_fused_loop_runs_the_paper_step_bit_for_bit(name: str) -> None:
    env_p, runs_p = _loop_run(name, "python")
    env_n, runs_n = _loop_run(name, "numba")
    for (mp, tp), (mn, tn) in zip(runs_p, runs_n, strict=True):
        assert mp == mn
        for field in ("nominal", "correction", "active", "fallback", "violation"):
            np.testing.assert_array_equal(getattr(tp, field), getattr(tn, field))
    np.testing.assert_array_equal(
        env_p.unwrapped.memory.last().input, env_n.unwrapped.memory.last().input
    )
    cp, cn = env_p.core, env_n.core
    assert cp.iteration == cn.iteration == 2
    assert cp.infeasible_steps == cn.infeasible_steps
    assert cp.recorded_iterations == cn.recorded_iterations
    np.testing.assert_array_equal(cp.iteration_model.ppd.psi, cn.iteration_model.ppd.psi)
    # and the numbers are the earlier implementation's
    for (m, tr), want in zip(runs_n, OLD_LOOP[name], strict=True):
        got = [float(tr.nominal.sum()), float(tr.correction.sum()), int(tr.active.sum())]
        assert got[2] == want[2]
        assert got[:2] == pytest.approx(want[:2], rel=1e-12)
        assert m["rmse"] == pytest.approx(want[3], rel=1e-12)


def test_a_subclass_with_its_own_filter_runs_the_python_loop() -> None:
    class Own(PaperFilter):
        def filter(self, *args: Any, **kwargs: Any) -> Any:
            return super().filter(*args, **kwargs)

    f = Own(1, 1e-3, -1.0, 1.0, backend="numba")
    f.start_iteration(np.full((11, 1), 1.0), None)
    assert f.fusion_stage() is None
    g = PaperFilter(1, 1e-3, -1.0, 1.0, backend="numba")
    assert g.fusion_stage() is None  # no iteration running
    g.start_iteration(np.full((11, 1), 1.0), None)
    stage = g.fusion_stage()
    assert stage is not None and stage.k == 0
    assert PaperFilter(1, 1e-3, -1.0, 1.0, backend="python").backend == "python"

"""The barrier options of DHICBFFilter: order, alpha1, axis, look_ahead (both backends run them:
they are options of the one step)."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import pytest

from safety_filter import DHICBFFilter, SafetyFilterWarning
from safety_filter.backends import numba_available
from safety_filter.errors import ConfigurationError
from safety_filter.testing import JointPlant

DT, UMAX = 1e-3, 0.7


def _make(**kw: Any) -> DHICBFFilter:
    return DHICBFFilter(1, DT, -UMAX, UMAX, **kw)


def _run(
    core: DHICBFFilter, bound: np.ndarray, steps: int, iterations: int = 1
) -> dict[str, np.ndarray]:
    """Full torque toward the bound on a noise-free rigid joint; true positions, inputs, records."""
    plant = JointPlant(np.array([0.63]), damping=0.1, friction=0.05, seed=0)
    qs, us, enforced, status = [], [], [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        for _ in range(iterations):
            plant.reset(np.zeros(1))
            y, v = plant.measure()
            core.start_iteration(bound, None, position=y, velocity=v)
            q = [plant.q[0]]
            for k in range(steps):
                u, rec = core.filter(k, np.array([UMAX]), y, v)
                plant.step(u)
                q.append(plant.q[0])
                us.append(u[0])
                enforced.append(rec.gammas[2, 0, 0])
                status.append(rec.status)
                y, v = plant.measure()
            core.observe_next(y)
            core.end_iteration()
            qs.append(q)
    return {
        "q": np.array(qs),
        "u": np.array(us),
        "enforced": np.array(enforced),
        "status": np.array(status),
    }


@pytest.mark.parametrize(
    ("kw", "words"),
    [
        ({"order": 3}, "order must be one of 1, 2"),
        ({"order": True}, "order must be one of 1, 2"),
        ({"order": "2"}, "order must be one of 1, 2"),
        ({"alpha1": "constant"}, '"braking" (the default) or a constant gain'),
        ({"alpha1": -1.0}, '"braking" (the default) or a constant gain'),
        ({"alpha1": True}, '"braking" (the default) or a constant gain'),
        ({"alpha1": math.nan}, '"braking" (the default) or a constant gain'),
        ({"alpha1": 2000.0}, "at most 1/dt"),
        ({"look_ahead": "no"}, "look_ahead must be True or False"),
        ({"axis": "space"}, "axis must be one of time, iteration"),
        ({"axis": "iteration"}, 'axis="iteration" needs order=1 and alpha1 a number in (0, 1]'),
        ({"axis": "iteration", "order": 1}, "needs order=1 and alpha1 a number"),
        ({"axis": "iteration", "order": 1, "alpha1": 3.0}, "needs order=1 and alpha1 a number"),
        ({"axis": "iteration", "order": 2, "alpha1": 0.5}, "needs order=1 and alpha1 a number"),
    ],
)
def test_invalid_options_name_the_valid_choices(kw: dict[str, Any], words: str) -> None:
    with pytest.raises(ConfigurationError, match=None) as exc:
        _make(backend="python", **kw)
    assert words in str(exc.value)


@pytest.mark.parametrize(
    "kw",
    [
        {"order": 1, "alpha1": 3.0},
        {"alpha1": 30.0},
        {"look_ahead": False},
        {"order": 1},
        {"order": 1, "alpha1": 0.5, "axis": "iteration"},
    ],
)
def test_non_default_options_run_on_both_backends_bit_for_bit(kw: dict[str, Any]) -> None:
    """Each variant of the barrier is an option of the one step: the compiled backend runs it
    too and gives the Python backend's numbers exactly (two iterations, so the iteration axis
    has a previous iteration)."""
    assert _make(**kw).backend == ("numba" if numba_available() else "python")
    if not numba_available():
        pytest.skip("the compiled backend needs the optional extra panda-ilc[fast] (numba)")
    bound = np.full((801, 1), 0.05)
    runs = {b: _run(_make(backend=b, **kw), bound, 800, iterations=2) for b in ("python", "numba")}
    for key in ("q", "u", "enforced"):
        np.testing.assert_array_equal(runs["python"][key], runs["numba"][key], err_msg=key)
    assert list(runs["python"]["status"]) == list(runs["numba"]["status"])
    assert set(runs["numba"]["status"]) - {"unconstrained"}  # the rows acted


def test_defaults_are_the_options_defaults() -> None:
    f = _make()
    assert f.backend == ("numba" if numba_available() else "python")
    o = f.options
    assert (o.order, o.alpha1, o.axis, o.look_ahead) == (2, "braking", "time", True)


def test_first_order_small_alpha_enforces_its_row_and_stays_inside() -> None:
    """order=1, α_1 = 1/s: the enforced Γ_1(k+1) = (h(k+1) − h(k))/dt + α_1 h(k+1) is >= 0 at
    every feasible step, and full torque toward a constant bound never passes it."""
    steps = 1500
    bound = np.full((steps + 1, 1), 0.2)
    core = _make(order=1, alpha1=1.0)
    r = _run(core, bound, steps, iterations=2)
    feasible = r["status"] != "infeasible"
    assert feasible.mean() > 0.95
    assert (r["enforced"][feasible] >= -1e-9).all()
    assert r["q"].max() <= 0.2 + 1e-4
    # the joint is stopped well before the bound: Γ_1 = ḣ + h >= 0 approaches it exponentially
    assert r["q"][:, -1].max() > 0.05


def test_first_order_differs_from_second_order() -> None:
    steps = 600
    bound = np.full((steps + 1, 1), 0.05)
    u1 = _run(_make(order=1, alpha1=1.0), bound, steps)["u"]
    u2 = _run(_make(backend="python"), bound, steps)["u"]
    assert not np.array_equal(u1, u2)


def test_constant_alpha1_plans_no_braking_curve() -> None:
    core = _make(alpha1=3.0)
    core.start_iteration(0.2, None)
    assert np.isnan(core.estimate.braking).all()
    assert np.isfinite(core.estimate.capacity).all()


def test_look_ahead_off_puts_the_rows_on_a_falling_bound() -> None:
    steps = 1500
    t = np.arange(steps + 1) * DT
    bound = (0.1 + 0.05 * np.sin(4.0 * np.pi * t))[:, None]  # falls faster than the joint brakes
    on, off = _make(backend="python"), _make(look_ahead=False)
    r_on, r_off = _run(on, bound, steps), _run(off, bound, steps)
    np.testing.assert_array_equal(off.envelope_upper, bound)
    assert (on.envelope_upper < bound - 1e-3).any()  # the envelope anticipates the fall
    assert not np.array_equal(r_on["u"], r_off["u"])
    assert not np.array_equal(r_on["q"], r_off["q"])


def test_look_ahead_off_is_the_default_on_a_bound_that_does_not_fall_fast() -> None:
    steps = 800
    bound = np.full((steps + 1, 1), 0.05)
    r_on = _run(_make(backend="python"), bound, steps)
    r_off = _run(_make(look_ahead=False), bound, steps)
    np.testing.assert_array_equal(r_on["u"], r_off["u"])


@pytest.mark.parametrize("alpha", [0.2, 0.5])
def test_iteration_axis_holds_the_joint_to_the_previous_iterations_barrier(alpha: float) -> None:
    """axis="iteration": h_i(k+1) >= (1 - α) h_{i-1}(k+1). Iteration 0 pushes nothing (the joint
    stays at 0 rad, h = 0.2 rad); in iteration 1 full torque toward the bound may then close
    only the fraction α of that distance: q <= α · 0.2 rad, wherever the step was feasible."""
    steps = 1500
    bound = np.full((steps + 1, 1), 0.2)
    core = _make(order=1, alpha1=alpha, axis="iteration", look_ahead=False, input_delay=0)
    plant = JointPlant(np.array([0.63]), damping=0.1, friction=0.05, seed=0)
    qs, feasible = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        for push in (0.0, UMAX):
            plant.reset(np.zeros(1))
            y, v = plant.measure()
            core.start_iteration(bound, None, position=y, velocity=v)
            q, ok, margin = [], [], []
            for k in range(steps):
                _, rec = core.filter(k, np.array([push]), y, v)
                plant.step(rec.applied)
                q.append(plant.q[0])
                ok.append(rec.status != "infeasible")
                margin.append(rec.gammas[2, 0, 0])
                y, v = plant.measure()
            core.observe_next(y)
            core.end_iteration()
            qs.append(np.array(q))
            feasible.append(np.array(ok))
    assert np.abs(qs[0]).max() < 1e-3  # iteration 0 did not move
    # on every step the row could keep: h_1(k+1) >= (1 - α) h_0(k+1), i.e. q <= α · 0.2 rad
    # (near that limit the one-step row cannot brake a moving joint: the fallback brakes)
    ok = feasible[1]
    assert ok.mean() > 0.1
    h0, h1 = 0.2 - qs[0], 0.2 - qs[1]
    assert (h1[ok] >= (1.0 - alpha) * h0[ok] - 1e-6).all()
    assert qs[1][ok].max() > 0.5 * alpha * 0.2  # the push gets close: the row is not over-tight
    # the record's enforced margin h(k+1) - (1 - α) h_0(k+1) on the data model's prediction
    assert (np.array(margin)[ok] >= -1e-12).all()

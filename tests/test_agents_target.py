"""The torque-feasible tracking target (``target="feasible"``, agents/plant.py).

The clipped reference with every corner replaced by a parabola of curvature a on the safe side:
inside the bounds, C¹, |y''| <= a at the corners, equal to y_d away from the bounds, per joint
and per bound (upper, lower, both, moving).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from agents import ILCAgent, InvalidAgentConfigError, MFIPCAgent, PDAgent, run_iteration
from agents.plant import (
    DEFAULT_TARGET_FRACTION,
    ENTRY,
    EXIT,
    available_deceleration,
    feasible_target,
)

DT = 1e-3


def _check_shape(
    g: np.ndarray, ref: np.ndarray, lo: np.ndarray, up: np.ndarray, a: float, far: float
) -> None:
    """Inside the bounds, C¹ with |y''| <= a where it differs from y_d, y_d elsewhere."""
    assert (g <= up + 1e-12).all() and (g >= lo - 1e-12).all()
    clipped = np.clip(ref, lo, up)
    dd = np.diff(g, 2, axis=0) / DT**2
    changed = np.abs(g - clipped) > 1e-12
    inner = changed[1:-1] | changed[:-2] | changed[2:]
    # Where the corners were rounded the curvature is bounded (a few % for the discretisation).
    assert (np.abs(dd[inner]) <= a * 1.02 + 1e-9).all()
    # C¹: no slope jump larger than what curvature a gives over one step anywhere near a corner.
    slope_jump = np.abs(np.diff(np.diff(g, axis=0), axis=0)) / DT
    assert (slope_jump[inner] <= a * DT * 1.02 + 1e-9).all()
    # y_d unchanged wherever it is farther than ``far`` (rad) from both bounds.
    away = (up - ref > far) & (ref - lo > far)
    np.testing.assert_array_equal(g[away], ref[away])


def _t(duration: float) -> np.ndarray:
    return np.arange(round(duration / DT) + 1) * DT


def test_a_ramp_into_a_flat_bound_gets_the_analytic_corner() -> None:
    t = _t(2.0)
    v, a = 0.1, 0.5
    ref = (v * (t - 1.0))[:, None]  # crosses the bound 0 at t = 1 s
    up = np.zeros_like(ref)
    lo = np.full_like(ref, -np.inf)
    g = feasible_target(ref, lo, up, DT, a)
    # The parabola tangent to both lines: largest cut v²/(8a) at the kink, spans v/a.
    assert np.max(np.clip(ref, lo, up) - g) == pytest.approx(v**2 / (8 * a), rel=1e-3)
    changed = np.flatnonzero(np.abs(g - np.minimum(ref, 0.0))[:, 0] > 1e-12)
    assert (changed[-1] - changed[0]) * DT == pytest.approx(v / a, abs=3 * DT)
    _check_shape(g, ref, lo, up, a, far=v**2 / (2 * a) + 1e-9)


@pytest.mark.parametrize("case", ["upper", "lower", "two_sided", "moving"])
def test_feasible_target_inside_c1_bounded_curvature_and_y_d_elsewhere(case: str) -> None:
    t = _t(10.0)
    w = 2 * np.pi / 10
    ref = 0.25 * (1 - np.cos(w * t))
    up = np.full_like(t, np.inf)
    lo = np.full_like(t, -np.inf)
    if case == "upper":
        up = 0.44 - 0.02 * np.cos(w * t)
    elif case == "lower":
        ref, lo = -ref, -(0.44 - 0.02 * np.cos(w * t))
    elif case == "two_sided":
        ref = 0.3 * np.sin(w * t) * (1 - np.cos(w * t))
        up, lo = np.full_like(t, 0.3), np.full_like(t, -0.3)
    else:
        up = 0.38 + 0.04 * np.sin(2 * np.pi * t / 2.5)
    a = 0.6
    g = feasible_target(ref[:, None], lo[:, None], up[:, None], DT, a)
    assert (g != ref[:, None]).any()  # something was rounded
    # Far = the largest stopping distance of a corner: (max relative slope)² / (2a).
    rel = np.max(np.abs(np.gradient(ref, DT))) + 0.11
    _check_shape(g, ref[:, None], lo[:, None], up[:, None], a, far=rel**2 / (2 * a))


def test_each_joint_uses_its_own_deceleration_and_corners_are_labelled() -> None:
    t = _t(4.0)
    ref = np.stack([0.1 * np.sin(np.pi * t / 4) * 2, -0.1 * np.sin(np.pi * t / 4) * 2], axis=1)
    up = np.array([0.1, np.inf]) * np.ones_like(ref)
    lo = np.array([-np.inf, -0.1]) * np.ones_like(ref)
    a = np.array([0.3, 1.2])
    corners = np.zeros(ref.shape, dtype=np.int8)
    g = feasible_target(ref, lo, up, DT, a, exit_deceleration=2 * a, corners=corners)
    for j in range(2):
        changed = np.abs(g[:, j] - np.clip(ref, lo, up)[:, j]) > 1e-12
        dd = np.abs(np.diff(g[:, j], 2)) / DT**2
        entry = np.flatnonzero(corners[:, j] & ENTRY)
        exit_ = np.flatnonzero(corners[:, j] & EXIT)
        assert entry.size and exit_.size and entry.max() < exit_.min()
        # entry corners at a, exit corners at 2a (the exit turn is the sharper one)
        assert dd[entry[1:-1] - 1].max() == pytest.approx(a[j], rel=0.02)
        assert dd[exit_[1:-1] - 1].max() == pytest.approx(2 * a[j], rel=0.02)
        assert changed.sum() > 0


def test_a_short_conflict_gets_one_deceleration_and_stays_inside() -> None:
    t = _t(2.0)
    ref = (0.1 - 2.0 * (t - 1.0) ** 2)[:, None]  # above the bound 0.098 for ~45 ms only
    up = np.full_like(ref, 0.098)
    lo = np.full_like(ref, -np.inf)
    g = feasible_target(ref, lo, up, DT, 0.5, exit_deceleration=5.0)
    assert (g <= up + 1e-12).all()
    dd = np.abs(np.diff(g[:, 0], 2)) / DT**2
    changed = np.abs(g - np.minimum(ref, up))[:, 0] > 1e-12
    assert changed.any()
    # One corner of the smaller deceleration over the whole bump (the reference's own
    # curvature, 4 rad/s², is not a rounded corner and stays outside it).
    assert dd[changed[1:-1]].max() <= max(0.5 * 1.02, 0.0) + 1e-9


def test_no_conflict_gives_y_d_exactly() -> None:
    t = _t(1.0)
    ref = (0.1 * np.sin(3 * t))[:, None]
    g = feasible_target(ref, np.full_like(ref, -1.0), np.full_like(ref, 1.0), DT, 0.5)
    np.testing.assert_array_equal(g, ref)


def test_available_deceleration_from_the_identified_model() -> None:
    a = available_deceleration(
        np.array([0.5, 2.0]), np.array([0.7, 0.7]), friction=np.array([-0.1, np.nan]),
        damping=np.array([1.0, 0.0]), speed=np.array([0.1, 0.1]),
    )  # fmt: skip
    np.testing.assert_allclose(a, [(0.7 - 0.1 - 0.1) / 0.5, 0.7 / 2.0])


@pytest.fixture
def env() -> Any:
    e = gym.make(
        "PandaILC-v0", duration=1.0, reference=lambda t: 0.2 * np.sin(np.pi * t) ** 2,
        upper_bound=0.1, lower_bound=-0.05,
    )  # fmt: skip
    yield e
    e.close()


def test_agents_follow_the_feasible_target_and_rederive_it_from_the_identified_inertia(
    env: Any,
) -> None:
    agent = MFIPCAgent(env, target="feasible", inertia_prior=1.0)
    task = env.unwrapped.task
    assert (agent.target_output <= task.upper + 1e-12).all()
    # iteration 0: the prior J = 1 kg·m² and no friction estimate
    fin, fout = DEFAULT_TARGET_FRACTION
    decel = agent.pd.target_deceleration
    assert decel is not None
    np.testing.assert_allclose(decel[:, 0], [fin * 0.7, fout * 0.7])
    before = agent.target_output.copy()
    # No inertial feedforward from a guessed inertia: none before the identification ...
    assert (agent.model_feedforward == 0).all()
    # ... but from the start when J is given.
    assert np.abs(MFIPCAgent(env, target="feasible", inertia=0.6).model_feedforward).max() > 0
    run_iteration(env, agent, seed=0)
    run_iteration(env, agent)
    est = agent.identification
    assert est is not None
    # The identification on this noise-free joint is accepted (else the rest proves nothing).
    assert est.accepted[0], est.reasons
    # Written out rather than through available_deceleration: the torque left after Coulomb
    # friction and viscous damping at the reference's top speed, over the identified inertia.
    top_speed = float(np.abs(np.diff(task.reference[:, 0])).max() / task.dt)
    room = 0.7 - abs(float(est.friction[0])) - abs(float(est.damping[0])) * top_speed
    avail = room / float(agent.inertia[0])
    assert 0 < avail < 0.7 / float(agent.inertia[0])  # friction and damping took their share
    decel = agent.pd.target_deceleration
    assert decel is not None
    # np.gradient's centred differences vs the forward ones here: equal to ~1e-4 relative.
    np.testing.assert_allclose(decel[:, 0], [fin * avail, fout * avail], rtol=1e-3)
    assert not np.array_equal(before, agent.target_output)
    # The inertial feedforward sits on the exit corners only (default "exit"): J·ÿ_target there,
    # 0 elsewhere; by default smoothed by a zero-phase low-pass that keeps its impulse.
    raw = MFIPCAgent(env, target="feasible", feedforward_cutoff=None)
    run_iteration(env, raw, seed=0)
    run_iteration(env, raw)
    corners = raw.pd.target_corners
    assert corners is not None
    exit_ = (corners[:-1, 0] & EXIT) != 0
    assert exit_.any()
    g = raw.target_output[:, 0]
    acc = np.gradient(np.gradient(g, task.dt), task.dt)[:-1]
    ff_raw = raw.model_feedforward[:, 0]
    np.testing.assert_allclose(ff_raw[exit_], raw.inertia[0] * acc[exit_])
    assert (ff_raw[~exit_] == 0).all()
    ff = agent.model_feedforward[:, 0]  # smoothed (identified J within 1 % of raw's)
    assert ff.sum() == pytest.approx(ff_raw.sum(), rel=0.05)
    assert np.abs(ff).max() < np.abs(ff_raw).max()
    for other in (ILCAgent(env, target="feasible"), PDAgent(env, target="feasible")):
        ref = other.pd.reference if isinstance(other, ILCAgent) else other.feedback.reference
        assert (ref <= task.upper + 1e-12).all() and (ref >= task.lower - 1e-12).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target": "bogus"}, r"target must be one of \('desired', 'safe', 'feasible'\)"),
        ({"target": "feasible", "target_fraction": 0.0}, r"target_fraction must be .* \(0, 1\]"),
        ({"target": "feasible", "target_fraction": 1.5}, r"target_fraction must be .* \(0, 1\]"),
        ({"target": "feasible", "target_fraction": (0.5, 0.5, 0.5)}, "pair \\(entry, exit\\)"),
        ({"target": "feasible", "target_fraction": "x"}, "target_fraction must be"),
        ({"target": "feasible", "inertial_feedforward": "x"}, r"True, False or one of \('auto'"),
        ({"inertial_feedforward": "exit"}, "needs target='feasible'"),
    ],
)
def test_bad_target_options_fail_with_the_valid_choices(
    env: Any, kwargs: dict[str, Any], match: str
) -> None:
    for cls in (MFIPCAgent, ILCAgent):
        with pytest.raises(InvalidAgentConfigError, match=match):
            cls(env, **kwargs)
    if "inertial_feedforward" not in kwargs:
        with pytest.raises(InvalidAgentConfigError, match=match):
            PDAgent(env, **kwargs)

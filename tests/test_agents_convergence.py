"""Learning agents on a small linear plant whose perfect input is known, and on PandaILC-v0."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_recording_actions
from gymnasium import spaces

from agents import ILCAgent, MFIPCAgent, PDAgent, run_iteration
from panda_ilc_env.memory import IterationMemory, make_record


class LinearJointEnv(gym.Env[np.ndarray, np.ndarray]):
    """``J v̇ = u - b v``, ``ẏ = v`` by semi-implicit Euler at ``dt``: a damped double integrator.

    Exposes the attributes the agents read from ``env.unwrapped`` (task, memory, horizon, ...),
    but not the plant: the inertia is private, so the agents have to identify it. The input that
    tracks ``y_d`` exactly is known in closed form (:meth:`perfect_input`).
    """

    def __init__(self, duration: float = 2.0, dt: float = 1e-3, inertia: float = 0.63) -> None:
        self.dt, self.horizon, self.n_joints = dt, round(duration / dt), 1
        self.joint_ids, self._inertia, self.damping = (1,), inertia, 0.1
        self.torque_limit = np.array([0.7])
        T = self.horizon
        t = np.arange(T + 1) * dt
        ref = (0.1 * (1 - np.cos(2 * np.pi * t / duration)))[:, None]
        self.task = SimpleNamespace(
            dt=dt,
            time=t,
            reference=ref,
            upper=np.full_like(ref, np.inf),
            lower=np.full_like(ref, -np.inf),
            conflict=np.zeros_like(ref, dtype=bool),
        )
        self.observation_layout = {"q": slice(0, 1), "qd": slice(1, 2)}
        self.observation_space = spaces.Box(-10, 10, (2,), dtype=np.float32)
        self.action_space = spaces.Box(-0.7, 0.7, (1,), dtype=np.float32)
        self.memory = IterationMemory(8)
        self.iteration, self._started = 0, False

    def perfect_input(self) -> np.ndarray:
        y = self.task.reference[:, 0]
        v = np.concatenate([[0.0], np.diff(y) / self.dt])
        u = self._inertia * np.diff(v) / self.dt + self.damping * v[:-1]
        return u[:, None]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        if seed is not None or not self._started:
            self.memory.clear()
            self.iteration, self._started = 0, True
        else:
            self.iteration += 1
        T = self.horizon
        self._y, self._v, self._u = np.zeros((T + 1, 1)), np.zeros((T + 1, 1)), np.zeros((T, 1))
        self.k = 0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return np.array([self._y[self.k, 0], self._v[self.k, 0]], dtype=np.float32)

    def step(self, action: Any) -> Any:
        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -0.7, 0.7))
        k, J, b, dt = self.k, self._inertia, self.damping, self.dt
        self._u[k] = u
        self._v[k + 1] = self._v[k] + dt * (u - b * self._v[k]) / J
        self._y[k + 1] = self._y[k] + dt * self._v[k + 1]
        self.k = k + 1
        done = self.k >= self.horizon
        info: dict[str, Any] = {}
        if done:
            e = self.task.reference - self._y
            metrics = {"rmse": float(np.sqrt(np.mean(e**2)))}
            self.memory.append(
                make_record(
                    iteration=self.iteration, status="complete", length=self.horizon,
                    output=self._y, velocity=self._v, input=self._u,
                    reference=self.task.reference, upper=self.task.upper,
                    lower=self.task.lower, metrics=metrics,
                )
            )  # fmt: skip
            info["episode_metrics"] = metrics
        return self._obs(), 0.0, False, done, info


def _curve(env: gym.Env[Any, Any], agent: Any, n: int, seed: int = 0) -> list[float]:
    return [run_iteration(env, agent, seed=seed if i == 0 else None)["rmse"] for i in range(n)]


def _assert_monotone(curve: list[float], start: int, tol: float = 1.02) -> None:
    for i in range(start + 1, len(curve)):
        assert curve[i] <= curve[i - 1] * tol, f"error rose at iteration {i}: {curve}"


@pytest.mark.parametrize(
    "make_agent",
    [
        pytest.param(lambda env: MFIPCAgent(env), id="mfipc-lead"),
        pytest.param(lambda env: MFIPCAgent(env, control_law="full"), id="mfipc-lead-eq13"),
        pytest.param(lambda env: ILCAgent(env), id="ilc"),
    ],
)
def test_learners_converge_monotonically_to_the_known_input(make_agent: Any) -> None:
    env = LinearJointEnv()
    agent = make_agent(env)
    curve = _curve(env, agent, 30)
    applied = env.memory.last().input
    # The reference: PD alone on the gains identified from iteration 0 (the same data, so the
    # same estimate); a learner's iteration 0 ran on the stiffer prior gains.
    pd_curve = _curve(env, PDAgent(env), 2)
    assert agent.inertia == pytest.approx([0.63], rel=1e-3)
    assert curve[-1] < pd_curve[1] / 100.0, (curve, pd_curve)
    # Iteration 1 switches to the identified (softer) gains, so monotone from iteration 2 on.
    _assert_monotone(curve, start=1)
    # The learned feedforward approaches the closed-form perfect input (the feedback fades).
    u_star = env.perfect_input()
    mid = slice(100, env.horizon - 100)  # the Q-filter keeps the end values; compare inside
    assert np.abs(applied[mid] - u_star[mid]).max() < 0.02 * np.abs(u_star).max()


def test_learning_rate_is_about_what_the_design_predicts() -> None:
    # ILC with γ = 0.5 kp on the PD loop: low-frequency error halves per iteration (measured
    # from iteration 2 on: iteration 1 is the first on the identified gains).
    env = LinearJointEnv()
    curve = _curve(env, ILCAgent(env), 7)
    ratios = np.array(curve[3:7]) / np.array(curve[2:6])
    assert (ratios > 0.3).all() and (ratios < 0.7).all(), ratios


def test_paper_variant_does_not_converge_on_a_double_integrator() -> None:
    # The documented failure of the literal scheme (docs/method_mfipc.md): u(k) paired with
    # y(k+1) and a feedforward-only update on a near-double integrator.
    # "Does not converge" alone would pass for an agent that does nothing, so: the same plant and
    # iteration count give the 5x cut to the converging variant, while the literal one updates
    # every iteration and drives the error up (its documented failure), not merely flat.
    env = LinearJointEnv()
    paper = MFIPCAgent(env, variant="paper")
    curve = _curve(env, paper, 10)
    assert paper.update_count == 9
    assert min(curve[1:]) > 0.2 * curve[0], curve
    assert max(curve) > 2.0 * curve[0], curve
    env = LinearJointEnv()
    lead = _curve(env, MFIPCAgent(env), 10)
    assert lead[-1] < 0.2 * lead[0], lead


def test_feedforward_only_lead_variant_is_not_monotone() -> None:
    # Phase lead alone cannot fix a double integrator (phase -180° at low frequency): the error
    # rises (by more than 2 %) at some iteration, the first one included.
    env = LinearJointEnv()
    curve = _curve(env, MFIPCAgent(env, feedback=False), 10)
    rises = [i for i in range(1, len(curve)) if curve[i] > 1.02 * curve[i - 1]]
    assert rises, curve
    assert curve[1] > curve[0], curve


def test_learning_is_deterministic_under_a_seed() -> None:
    runs = []
    for _ in range(2):
        env = LinearJointEnv()
        runs.append(_curve(env, MFIPCAgent(env), 4, seed=3))
    assert runs[0] == runs[1]


def test_new_trial_forgets_what_was_learned() -> None:
    env = LinearJointEnv()
    agent = MFIPCAgent(env)
    first = _curve(env, agent, 4)
    again = _curve(env, agent, 2)  # seeded reset: iteration 0 of a new trial
    assert again[0] == pytest.approx(first[0], rel=1e-12)
    assert np.all(agent.plan != 0.0)  # iteration 1 of the new trial planned again


class _ClampWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """A stand-in for a safety filter: caps the torque at ``cap`` (N·m)."""

    def __init__(self, env: gym.Env[Any, Any], cap: float) -> None:
        super().__init__(env)
        self.cap = cap
        self.requests: list[float] = []

    def step(self, action: Any) -> Any:
        self.requests.append(float(np.asarray(action).reshape(-1)[0]))
        return self.env.step(np.minimum(np.asarray(action, dtype=np.float64), self.cap))


def _plan_peaks(variant: str, naive: bool) -> tuple[list[float], Any]:
    env = _ClampWrapper(LinearJointEnv(), cap=0.05)  # the task needs ~0.1 N·m: always clamped
    agent = MFIPCAgent(env, variant=variant)  # type: ignore[arg-type]
    if naive:  # a learner that integrates its own plan instead of what was applied
        agent.realised_feedforward = lambda rec: agent.plan.copy()  # type: ignore[method-assign]
    peaks = []
    for i in range(20):
        run_iteration(env, agent, seed=0 if i == 0 else None)
        peaks.append(float(agent.plan.max()))
    return peaks, env


@pytest.mark.parametrize("variant", ["lead", "paper"])
def test_learning_from_the_applied_input_does_not_wind_up(variant: str) -> None:
    peaks, env = _plan_peaks(variant, naive=False)
    # Each update restarts from the applied (clamped) torque, so the plan settles (after a
    # transient while the gains switch from the prior to the identified inertia).
    assert abs(peaks[-1] - peaks[-4]) < 0.01, peaks
    # The clamp did act: the agent asked for more than the cap (the applied record is at most
    # the cap by the wrapper's construction, so it is not what is checked here).
    assert max(env.requests) > 2 * env.cap, max(env.requests)


def test_paper_variant_plan_settles_one_increment_above_the_cap() -> None:
    peaks, env = _plan_peaks("paper", naive=False)
    # Its plan is the last applied torque (<= the cap) plus one increment, not the torque limit.
    assert peaks[-1] < 0.65, peaks
    assert max(env.requests) < 0.65, max(env.requests)  # what it asked for, before the clamp


def test_the_wind_up_check_catches_a_learner_that_ignores_the_filter() -> None:
    peaks, _ = _plan_peaks("lead", naive=True)
    assert peaks[-1] - peaks[-4] > 0.1, peaks


def test_pd_agent_tracks_and_does_not_learn() -> None:
    env = LinearJointEnv()
    agent = PDAgent(env)
    curve = _curve(env, agent, 3)
    # Iteration 0 on the prior gains, then the identified ones, and nothing changes after that.
    assert curve[1] < 5e-3 and curve[1] == curve[2] and curve[0] != curve[1]
    assert agent.inertia == pytest.approx([0.63], rel=1e-3)
    known = PDAgent(env, inertia=0.63)
    fixed = _curve(env, known, 2)
    assert fixed[0] == fixed[1] == pytest.approx(curve[2], rel=1e-9)


# ------------------------------------------------------------------ the Panda itself
def _panda(**kw: Any) -> Any:
    kw.setdefault("duration", 2.0)
    kw.setdefault("reference", lambda t: 0.1 * (1 - np.cos(np.pi * t)))
    return gym.make("PandaILC-v0", scenario="no_conflict", **kw)


def test_mfipc_learns_on_the_panda_with_torque_in_bounds() -> None:
    env = _panda()
    agent = MFIPCAgent(env)
    curve, peak = [], 0.0
    for i in range(12):
        m, asked = run_recording_actions(env, agent, seed=0 if i == 0 else None)
        curve.append(m["rmse"])
        peak = max(peak, float(np.abs(asked).max()))  # the agent's own output, before the env
    assert curve[-1] < curve[0] / 10.0, curve
    _assert_monotone(curve, start=2, tol=1.05)
    assert peak <= 0.7 + 1e-12
    assert agent.update_count == 11


def test_agents_on_a_multi_joint_panda() -> None:
    env = gym.make(
        "PandaILC-v0", scenario="multi_joint", duration=2.0, no_upper_bound=True,
        no_lower_bound=True,
    )  # fmt: skip
    for agent in (ILCAgent(env), MFIPCAgent(env)):
        curve = [run_iteration(env, agent, seed=0 if i == 0 else None)["rmse"] for i in range(7)]
        assert curve[-1] < curve[1] / 4.0, curve  # from the first iteration on identified gains
        assert agent.plan.shape == (2000, 2)
    # Each joint's PPD starts at its own loop gain 1/kp (joint 1 and joint 4 differ).
    np.testing.assert_allclose(agent.psi_init, 1.0 / agent.pd.kp)
    assert agent.psi_init[0] != agent.psi_init[1]

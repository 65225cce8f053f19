"""The compiled loop (agents.loop) against the Python path of run_iteration: same numbers.

Both paths run whole iterations of the same seeded trial; every buffer the iteration leaves
behind must be identical (bit for bit: the kernels do the reference's operations in its order):
the env's memory (outputs, velocities, inputs, status), its metrics, the agent's plan and
feedback log, the filter's model and counters.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env
from agents import ILCAgent, IterationTrace, MFIPCAgent, PDAgent, run_iteration
from agents.errors import AgentError
from agents.loop import loop_backend
from panda_ilc_env import InvalidActionError
from safety_filter import DHICBFSafetyFilter

numba = pytest.importorskip("numba", reason="the compiled loop needs the optional extra [fast]")

AGENTS = {
    "mfipc": lambda env: MFIPCAgent(env),
    "mfipc-paper": lambda env: MFIPCAgent(env, variant="paper"),
    "ilc": lambda env: ILCAgent(env),
    "pd": lambda env: PDAgent(env),
}


def _random_task(seed: int) -> dict[str, Any]:
    """A random task: scenario, joints, box, sensor noise, disturbance, payload."""
    rng = np.random.default_rng(seed)
    n = int(rng.choice([1, 2, 3, 7]))
    if n == 7:
        where: dict[str, Any] = {"scenario": str(rng.choice(["seven_joints", "multi_joint"]))}
    else:  # the joints whose start pose is 0 rad, where the scenario references start
        joints = rng.choice([1, 3, 5], size=n, replace=False)
        where = {
            "scenario": str(rng.choice(["paper", "moving_boundary", "two_sided"])),
            "joints": sorted(int(j) for j in joints),
        }
    return {
        **where,
        "duration": float(rng.choice([0.6, 1.0])),
        "torque_limit": float(rng.uniform(0.5, 2.0)),
        "measurement_noise": float(rng.choice([0.0, 2e-5])),
        "disturbance": float(rng.choice([0.0, 0.05])),
        "payload_mass": float(rng.choice([0.0, 0.5])),
        "initial_state_noise": float(rng.choice([0.0, 1e-4])),
    }


def _run(task: dict[str, Any], agent: str, filtered: bool, backend: str, iterations: int):
    env: Any = gym.make("PandaILC-v0", **task)
    if filtered:
        env = DHICBFSafetyFilter(env)
    ag = AGENTS[agent](env)
    choice = loop_backend(env, ag, backend)
    trace = IterationTrace(env.unwrapped.horizon, env.unwrapped.n_joints)
    metrics = [
        run_iteration(env, ag, seed=3 if i == 0 else None, backend=backend, trace=trace)
        for i in range(iterations)
    ]
    return env, ag, choice, metrics, trace


def _same(a: Any, b: Any) -> bool:
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


def _compare(task: dict[str, Any], agent: str, filtered: bool, iterations: int = 3) -> None:
    ep, ap, cp, mp, tp = _run(task, agent, filtered, "python", iterations)
    en, an, cn, mn, tn = _run(task, agent, filtered, "numba", iterations)
    for name in ("nominal", "correction", "active", "fallback", "violation", "steps"):
        assert _same(getattr(tp, name), getattr(tn, name)), name
    assert tp.steps == ep.unwrapped.horizon and np.isfinite(tp.nominal).all()
    assert cp.backend == "python" and cn.backend == "numba", cn.reason
    for a, b in zip(mp, mn, strict=True):
        assert a.keys() == b.keys()
        assert all(_same(a[k], b[k]) for k in a), (a, b)
    rp, rn = list(ep.unwrapped.memory), list(en.unwrapped.memory)
    assert len(rp) == len(rn) == iterations
    for a, b in zip(rp, rn, strict=True):
        assert (a.iteration, a.status, a.length) == (b.iteration, b.status, b.length)
        for field in ("output", "velocity", "input"):
            assert _same(getattr(a, field), getattr(b, field)), field
    assert _same(ep.unwrapped.trajectory()["output_true"], en.unwrapped.trajectory()["output_true"])
    if hasattr(ap, "plan"):
        assert _same(ap.plan, an.plan)
    if getattr(ap, "use_feedback", False):
        assert _same(ap._fb_log, an._fb_log)
    if filtered:
        fp, fn = ep.core, en.core
        assert fp.infeasible_steps == fn.infeasible_steps
        assert fp.iteration == fn.iteration
        # the filter's whole state: observer, statistics, gains, gain interval, curves, record
        sp, sn = fp.arrays.snapshot(), fn.arrays.snapshot()
        for name in sp:
            assert _same(sp[name], sn[name]), name
        for name in ("c_max", "c_min", "c_max_receding", "c_min_receding", "identified"):
            assert _same(getattr(fp.model, name), getattr(fn.model, name)), name


@pytest.mark.parametrize("agent", sorted(AGENTS))
@pytest.mark.parametrize("filtered", [True, False], ids=["filtered", "bare"])
def test_paper_task_same_numbers(agent: str, filtered: bool) -> None:
    _compare({"scenario": "paper", "duration": 2.0}, agent, filtered)


@pytest.mark.parametrize("seed", range(6))
def test_random_tasks_same_numbers(seed: int) -> None:
    task = _random_task(seed)
    agent = ["mfipc", "ilc", "pd"][seed % 3]
    _compare(task, agent, filtered=seed % 2 == 0)


def test_seven_joints_filtered_same_numbers() -> None:
    _compare({"scenario": "seven_joints", "duration": 2.0}, "mfipc", filtered=True, iterations=2)


@pytest.mark.usefixtures("in_tmp_dir")  # MuJoCo logs the divergence to MUJOCO_LOG.TXT
def test_divergence_is_handled_as_in_python() -> None:
    out = []
    for backend in ("python", "numba"):
        env: Any = DHICBFSafetyFilter(gym.make("PandaILC-v0", duration=1.0))
        env.unwrapped.model.dof_damping[0] = -1e6  # the integration blows up within steps
        ag = PDAgent(env, inertia=0.3)
        tr = IterationTrace(env.unwrapped.horizon, 1)
        m = run_iteration(env, ag, seed=0, backend=backend, trace=tr)
        rec = env.unwrapped.memory.last(complete_only=False)
        assert rec.status == "unstable" and rec.length < env.unwrapped.horizon
        assert tr.steps == rec.length
        out.append((m, rec, env.core.iteration, tr))
        run_iteration(env, ag, backend=backend)  # the next iteration starts normally
    (ma, ra, ia, ta), (mb, rb, ib, tb) = out
    assert all(_same(ma[k], mb[k]) for k in ma) and ia == ib
    for name in ("nominal", "correction", "active", "fallback", "violation"):
        assert _same(getattr(ta, name), getattr(tb, name)), name
    assert ra.length == rb.length and _same(ra.output, rb.output) and _same(ra.input, rb.input)


class _NaNPlan(MFIPCAgent):
    """An iterative agent whose plan holds a NaN at step 5 (no feedback: plan only)."""

    def start_iteration(self, env: Any) -> None:
        super().start_iteration(env)
        self.plan = self.plan.copy()
        self.plan[5] = np.nan


@pytest.mark.parametrize("backend", ["python", "numba"])
def test_non_finite_action_raises_as_in_python(backend: str) -> None:
    env = gym.make("PandaILC-v0", duration=0.1)
    ag = _NaNPlan(env, variant="paper")
    with pytest.raises(InvalidActionError):
        run_iteration(env, ag, seed=0, backend=backend)
    assert env.unwrapped.step_index == 5  # nothing applied at step 5


def test_backend_choice_says_why() -> None:
    env: Any = gym.make("PandaILC-v0", duration=0.1)
    ag = PDAgent(env)
    assert loop_backend(env, ag).backend == "numba"
    assert loop_backend(env, ag, "python").backend == "python"
    stats = gym.wrappers.RecordEpisodeStatistics(env)
    choice = loop_backend(stats, ag)
    assert choice.backend == "python" and "RecordEpisodeStatistics" in choice.reason
    with pytest.raises(AgentError, match="RecordEpisodeStatistics"):
        run_iteration(stats, ag, seed=0, backend="numba")
    slow = DHICBFSafetyFilter(env, backend="python")
    assert "python backend" in loop_backend(slow, ag).reason
    with pytest.raises(AgentError, match="valid: auto, python, numba"):
        loop_backend(env, ag, "fast")  # type: ignore[arg-type]


def test_a_wrapper_that_is_not_fusable_runs_the_python_path_unchanged() -> None:
    env: Any = gym.wrappers.RecordEpisodeStatistics(gym.make("PandaILC-v0", duration=0.2))
    ag = PDAgent(env)
    m = run_iteration(env, ag, seed=0)
    ref = gym.make("PandaILC-v0", duration=0.2)
    assert _same(m["rmse"], run_iteration(ref, PDAgent(ref), seed=0, backend="python")["rmse"])
    assert env.episode_count == 1  # the wrapper saw every step


def _deep_equal(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return (
            isinstance(b, dict) and a.keys() == b.keys() and all(_deep_equal(a[k], b[k]) for k in a)
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return _same(a, b) and np.shape(a) == np.shape(b)
    if isinstance(a, list | tuple):
        return (
            isinstance(b, list | tuple)
            and len(a) == len(b)
            and all(_deep_equal(x, y) for x, y in zip(a, b, strict=True))
        )
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return bool(a == b)


def _rl_chain(compiled: bool, formulation: str, filter_name: str, reward: str, duration: float):
    from agents.loop import CompiledDecisionRate
    from agents.residual import ResidualAction, ResidualLaw
    from agents.sb3 import wrap_filter
    from panda_ilc_env.wrappers import DecisionRate, NormalizedAction, TrackingReward

    env: Any = panda_ilc_env.PandaILCEnv("moving_boundary", duration=duration)
    env = wrap_filter(env, filter_name, {})
    if formulation != "torque":
        env = ResidualAction(env, ResidualLaw(formulation))
    if reward == "log_error":
        env = TrackingReward(env)
    rate = (CompiledDecisionRate if compiled else DecisionRate)(env, 20)
    return NormalizedAction(rate), rate


@pytest.mark.parametrize("formulation", ["torque", "residual_pd", "iteration_residual"])
@pytest.mark.parametrize("filter_name", ["dhi-cbf", "none"])
@pytest.mark.parametrize("reward", ["log_error", "env"])
def test_compiled_decision_rate_returns_what_decision_rate_returns(
    formulation: str, filter_name: str, reward: str
) -> None:
    runs = []
    for compiled in (False, True):
        env, rate = _rl_chain(compiled, formulation, filter_name, reward, duration=0.51)
        rng = np.random.default_rng(7)
        out = []
        for it in range(2):  # 510 steps: the last decision holds 10 plant steps
            out.append(env.reset(seed=2 if it == 0 else None))
            while True:
                a = rng.uniform(-1.0, 1.0, 1).astype(np.float32)
                step = env.step(a)
                out.append(step)
                if step[2] or step[3]:
                    break
        mem = [(r.output, r.input, r.velocity, r.metrics) for r in env.unwrapped.memory]
        runs.append((out, mem, rate))
    (a, ma, _), (b, mb, rate) = runs
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert _deep_equal(list(x), list(y)), (x, y)
    for x, y in zip(ma, mb, strict=True):
        assert all(_same(p, q) for p, q in zip(x[:3], y[:3], strict=True)) and x[3] == y[3]
    if formulation == "iteration_residual":  # no compiled law: every step ran in Python
        assert rate.compiled_steps == 0
    else:  # all but each iteration's last plant step
        assert rate.compiled_steps == 2 * (510 - 1)


@pytest.mark.usefixtures("in_tmp_dir")
def test_compiled_decision_rate_after_a_divergence_matches() -> None:
    outs = []
    for compiled in (False, True):
        env, _ = _rl_chain(compiled, "residual_pd", "dhi-cbf", "log_error", duration=1.0)
        env.unwrapped.model.dof_damping[0] = -1e6
        env.reset(seed=0)
        steps = []
        while True:
            step = env.step(np.array([0.3], dtype=np.float32))
            steps.append(step)
            if step[2] or step[3]:
                break
        outs.append(steps)
    assert len(outs[0]) == len(outs[1])
    for x, y in zip(*outs, strict=True):
        assert _deep_equal(list(x), list(y))
    assert outs[1][-1][4]["unstable"] is True


def test_an_act_or_step_set_on_the_instance_runs_the_python_loop() -> None:
    # a monkeypatched act or step must be called (e.g. a test recording the agent's actions)
    env: Any = gym.make("PandaILC-v0", duration=0.2)
    ag = PDAgent(env)
    calls = []
    act = ag.act
    ag.act = lambda obs, k: calls.append(k) or act(obs, k)  # type: ignore[method-assign]
    choice = loop_backend(env, ag)
    assert choice.backend == "python" and "act set on the instance" in choice.reason
    run_iteration(env, ag, seed=0)
    assert calls == list(range(env.unwrapped.horizon))
    del ag.act
    base = env.unwrapped
    step = base.step
    base.step = lambda a: step(a)  # type: ignore[method-assign]
    assert "step set on the instance" in loop_backend(env, ag).reason
    filt = DHICBFSafetyFilter(gym.make("PandaILC-v0", duration=0.2))
    fstep = filt.step
    filt.step = lambda a: fstep(a)  # type: ignore[method-assign]
    assert "step of its own" in loop_backend(filt, PDAgent(filt)).reason


def test_a_callback_runs_the_python_loop_and_cannot_be_compiled() -> None:
    env: Any = gym.make("PandaILC-v0", duration=0.1)
    ag = PDAgent(env)
    seen: list[int] = []
    run_iteration(env, ag, seed=0, callback=lambda r: seen.append(r.step))
    assert seen == list(range(env.unwrapped.horizon))  # every step seen: the Python loop ran
    with pytest.raises(AgentError, match="callback needs the Python loop"):
        run_iteration(env, ag, callback=lambda r: None, backend="numba")

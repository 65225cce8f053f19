"""The batched vector env (agents.vec_env) against SB3's DummyVecEnv over the same chains, and
the vectorised per-step terms it relies on (EnvStage.span_terms, DecisionTotals.add_span,
TrackingReward.rewards) against their one-step forms."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3", reason="the vector env needs the optional extra [rl]")

from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from agents.errors import AgentError
from agents.sb3 import RLEnvConfig, make_rl_env
from agents.vec_env import BatchedRLVecEnv, decision_rates, make_rl_vec_env
from panda_ilc_env import PandaILCEnv
from panda_ilc_env.wrappers import DecisionTotals, TrackingReward


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray | np.generic) or isinstance(b, np.ndarray | np.generic):
        x, y = np.asarray(a), np.asarray(b)
        if x.dtype.kind in "fc" and y.dtype.kind in "fc":
            return x.shape == y.shape and bool(np.array_equal(x, y, equal_nan=True))
        return x.shape == y.shape and bool(np.all(x == y))
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return bool(a == b)


def _run(venv: Any, steps: int, seed: int) -> list[Any]:
    rng = np.random.default_rng(seed)
    out = [venv.reset()]
    for _ in range(steps):
        a = rng.uniform(-1.0, 1.0, (venv.num_envs, *venv.action_space.shape)).astype(np.float32)
        out.append(venv.step(a))
    return out


def _compare(a: list[Any], b: list[Any]) -> None:
    assert _same(a[0], b[0])
    for t, (x, y) in enumerate(zip(a[1:], b[1:], strict=True)):
        assert _same(x[0], y[0]), f"observations differ at vector step {t}"
        assert _same(x[1], y[1]), f"rewards differ at vector step {t}"
        assert _same(x[2], y[2]), f"dones differ at vector step {t}"
        for i, (p, q) in enumerate(zip(x[3], y[3], strict=True)):
            p, q = dict(p), dict(q)
            # Monitor rounds its episode return, VecMonitor does not: compare the lengths
            ep_p, ep_q = p.pop("episode", None), q.pop("episode", None)
            assert (ep_p is None) == (ep_q is None)
            if ep_p is not None:
                assert ep_p["l"] == ep_q["l"] and ep_p["r"] == pytest.approx(ep_q["r"], rel=1e-5)
            assert _same(p, q), f"info of env {i} differs at vector step {t}"


CHAINS = [
    ("paper", "residual_pd", "dhi-cbf", "log_error"),
    ("paper", "torque", "none", "env"),
    ("moving_boundary", "torque", "dhi-cbf", "env"),
    ("multi_joint", "residual_pd", "dhi-cbf", "log_error"),
    ("seven_joints", "residual_pd", "dhi-cbf", "log_error"),
    ("paper", "iteration_residual", "dhi-cbf", "log_error"),
]


@pytest.mark.parametrize(("scenario", "formulation", "filter_name", "reward"), CHAINS)
def test_batched_returns_what_dummy_vec_env_returns(
    scenario: str, formulation: str, filter_name: str, reward: str
) -> None:
    """Two and more episodes per env (auto-reset, terminal observations), three envs."""
    cfg = RLEnvConfig(
        scenario=scenario, env_kwargs={"duration": 0.51}, filter=filter_name, repeat=20,
        formulation=formulation, reward=reward,
    )  # fmt: skip
    ref = _run(make_rl_vec_env(cfg, 3, seed=4, batched=False), 60, seed=1)
    venv = make_rl_vec_env(cfg, 3, seed=4, batched=True)
    got = _run(venv, 60, seed=1)
    assert venv.venv.batched_envs == 3  # type: ignore[attr-defined]
    _compare(ref, got)
    assert any(bool(np.any(s[2])) for s in got[1:])  # episodes ended in the run


def test_an_env_of_another_shape_steps_through_its_wrappers() -> None:
    cfg = RLEnvConfig(scenario="paper", env_kwargs={"duration": 0.31}, filter="dhi-cbf")

    def plain() -> Any:
        return make_rl_env(cfg)

    def monitored() -> Any:
        return Monitor(make_rl_env(cfg))

    ref = DummyVecEnv([plain, monitored, plain])
    venv = BatchedRLVecEnv([plain, monitored, plain])
    assert venv.batched_envs == 2
    for v in (ref, venv):
        v.seed(3)
    _compare(_run(ref, 40, seed=2), _run(venv, 40, seed=2))


def test_returned_infos_are_the_callers_own() -> None:
    """Mutating what one step returned changes nothing the envs keep."""
    cfg = RLEnvConfig(scenario="paper", env_kwargs={"duration": 0.31}, filter="dhi-cbf")
    venvs = [make_rl_vec_env(cfg, 2, seed=0, batched=b, monitor=False) for b in (False, True)]
    rng = np.random.default_rng(0)
    for v in venvs:
        v.reset()
    outs: list[list[Any]] = [[], []]
    for _ in range(20):
        a = rng.uniform(-1, 1, (2, 1)).astype(np.float32)
        for j, v in enumerate(venvs):
            step = v.step(a)
            outs[j].append(step)
            if j == 1:  # vandalise the batched env's infos
                for info in step[3]:
                    info["safety_filter"]["applied"][:] = 99.0
                    info["violation"] = -1.0
                    info.clear()
    for x, y in zip(outs[0][1:], outs[1][1:], strict=True):
        assert _same(x[0], y[0]) and _same(x[1], y[1])
    mem = [v.get_attr("unwrapped")[0].memory for v in venvs]
    for r0, r1 in zip(mem[0], mem[1], strict=True):
        assert np.array_equal(r0.input, r1.input, equal_nan=True)


def test_bad_actions_and_sizes_are_agent_errors() -> None:
    cfg = RLEnvConfig(scenario="paper", env_kwargs={"duration": 0.11})
    with pytest.raises(AgentError, match="n_envs"):
        make_rl_vec_env(cfg, 0)
    venv = make_rl_vec_env(cfg, 2, monitor=False)
    venv.reset()
    with pytest.raises(AgentError, match="actions for 2 envs"):
        venv.step(np.zeros((3, 1), dtype=np.float32))


@pytest.mark.parametrize("scenario", ["paper", "multi_joint", "seven_joints"])
def test_span_terms_are_the_steps_terms(scenario: str) -> None:
    """EnvStage.span_terms against the env's per-step info: exact for one joint, to rounding
    (1e-12 relative) for several (a vectorised dot product may add in another order)."""
    env = PandaILCEnv(scenario, duration=0.3, measurement_noise=1e-4)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    infos = []
    for _ in range(200):
        _, r, _, _, info = env.step(rng.uniform(-0.5, 0.5, env.n_joints).astype(np.float32))
        infos.append((r, info))
    es = env.fusion_stage()
    assert es is not None
    terms = es.span_terms(1, 200)
    exact = env.n_joints == 1
    for name in ("reward_tracking", "reward_effort", "cost", "violation"):
        want = np.array([i[name] for _, i in infos])
        got = getattr(terms, name)
        if exact or name in ("cost", "violation"):
            assert np.array_equal(got, want), name
        else:
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0, err_msg=name)
    np.testing.assert_allclose(
        terms.reward_tracking + terms.reward_effort, [r for r, _ in infos], rtol=1e-12, atol=0.0
    )


def test_add_span_adds_as_add_does() -> None:
    rng = np.random.default_rng(3)
    for m in (0, 1, 7, 20):
        rows = rng.normal(size=(4, m)) * 10.0 ** rng.integers(-8, 3, size=(4, m))
        viol = np.abs(rng.normal(size=m))
        one, many = DecisionTotals(), DecisionTotals()
        one.total = many.total = 0.3  # a decision already under way
        for k in range(m):
            one.add(
                rows[0, k],
                {"reward_tracking": rows[1, k], "reward_effort": rows[2, k], "cost": rows[3, k],
                 "violation": viol[k]},
            )  # fmt: skip
        from panda_ilc_env.stage import SpanTerms

        many.add_span(rows[0], SpanTerms(rows[1], rows[2], rows[3], viol))
        assert one.info({}) == many.info({}) and one.total == many.total


def test_log_error_rewards_are_rewrites() -> None:
    env = TrackingReward(PandaILCEnv("paper", duration=0.1))
    rng = np.random.default_rng(5)
    r = -np.abs(rng.normal(size=50)) * 10.0 ** rng.integers(-14, 2, size=50)
    r[:3] = (0.0, -0.0, 1e-300)
    many = env.rewards(r)
    one = [env.rewrite(0.0, {"reward_tracking": x}) for x in r]
    assert many.tolist() == one


def test_compiled_time_is_counted_and_within_the_wall_time() -> None:
    pytest.importorskip("numba", reason="the compiled decision rate needs the fast extra")
    import time

    from agents.loop import CompiledDecisionRate

    env = make_rl_env(RLEnvConfig(scenario="paper", env_kwargs={"duration": 0.51}))
    rate = env
    while not isinstance(rate, CompiledDecisionRate):
        rate = rate.env  # type: ignore[attr-defined]
    env.reset(seed=0)
    t0 = time.perf_counter_ns()
    for _ in range(20):
        env.step(np.zeros(1, dtype=np.float32))
    wall = time.perf_counter_ns() - t0
    assert rate.compiled_steps == 20 * 20
    assert 0 < rate.compiled_ns < wall


@pytest.mark.parametrize("filter_name", ["none", "dhi-cbf"])
def test_mixed_tasks_compile_and_match_the_python_decision_rate(filter_name: str) -> None:
    """The shipped checkpoints' training chain (a TaskSampler drawing a task per iteration)
    runs its held steps compiled, with the numbers of the Python decision rate."""
    pytest.importorskip("numba", reason="the compiled decision rate needs the fast extra")
    cfg = RLEnvConfig(
        scenario="paper", env_kwargs={"duration": 0.51}, filter=filter_name,
        formulation="residual_pd", reward="log_error", tasks="mixed", iterations_per_task=1,
    )  # fmt: skip
    ref_env = make_rl_vec_env(cfg, 2, seed=6, batched=False)
    for rate in decision_rates(ref_env):
        rate.use_compiled = False
    ref = _run(ref_env, 80, seed=3)
    venv = make_rl_vec_env(cfg, 2, seed=6, batched=True)
    got = _run(venv, 80, seed=3)
    _compare(ref, got)
    assert venv.get_attr("tasks_drawn") == ref_env.get_attr("tasks_drawn")
    assert min(venv.get_attr("tasks_drawn")) >= 3  # tasks were swapped
    assert all(rate.compiled_steps > 0 for rate in decision_rates(venv))


@pytest.mark.usefixtures("in_tmp_dir")  # MuJoCo writes its warning log to the working directory
def test_a_task_sampler_counts_an_iteration_that_diverged_in_compiled_code() -> None:
    pytest.importorskip("numba", reason="the compiled decision rate needs the fast extra")
    from agents.loop import CompiledDecisionRate
    from agents.residual import ResidualAction, ResidualLaw
    from panda_ilc_env.wrappers import NormalizedAction, TaskSampler

    def unstable(rng: np.random.Generator) -> Any:
        env = PandaILCEnv("paper", duration=1.0)
        env.model.dof_damping[0] = -1e6
        return env

    drawn = []
    for compiled in (False, True):
        sampler = TaskSampler(unstable, iterations_per_task=2, seed=0)
        rate = CompiledDecisionRate(ResidualAction(sampler, ResidualLaw("residual_pd")), 20)
        rate.use_compiled = compiled
        env = NormalizedAction(rate)
        env.reset(seed=0)
        seen = []
        for _ in range(5):  # five diverged iterations: a new task after every second one
            while True:
                step = env.step(np.array([0.3], dtype=np.float32))
                if step[2] or step[3]:
                    assert step[4]["unstable"] is True
                    break
            env.reset()
            seen.append(sampler.tasks_drawn)
        drawn.append(seen)
        assert (rate.compiled_steps > 0) == compiled
    assert drawn[0] == drawn[1] == [2, 3, 3, 4, 4]  # the seeded reset draws the second


def test_decision_rates_reach_each_env_or_say_why_not() -> None:
    from stable_baselines3.common.vec_env import SubprocVecEnv

    cfg = RLEnvConfig(scenario="paper", env_kwargs={"duration": 0.11})
    venv = make_rl_vec_env(cfg, 2)  # under a VecMonitor
    rates = decision_rates(venv)
    assert len(rates) == 2 and rates[0] is not rates[1]
    plain = DummyVecEnv([lambda: PandaILCEnv("paper", duration=0.11)])
    with pytest.raises(AgentError, match="no DecisionRate"):
        decision_rates(plain)
    remote = SubprocVecEnv([lambda: make_rl_env(cfg)], start_method="spawn")
    try:
        with pytest.raises(AgentError, match="other processes"):
            decision_rates(remote)
    finally:
        remote.close()


def test_native_vec_env_equals_dummy_vec_env_over_the_same_envs() -> None:
    """SB3's view of the native vector env: the observations, rewards, dones and per-env infos
    (terminal observation, TimeLimit.truncated) of a DummyVecEnv over the same filtered envs,
    across iterations, seeded as SB3 seeds."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.vec_env import make_native_vec_env
    from panda_ilc_env.env import PandaILCEnv
    from safety_filter import DHICBFSafetyFilter

    kw = {"duration": 0.02, "measurement_noise": 1e-4, "initial_state_noise": 1e-3}
    n = 3
    native = make_native_vec_env(n, safety_filter=True, **kw)
    dummy = DummyVecEnv([lambda: DHICBFSafetyFilter(PandaILCEnv(**kw))] * n)
    try:
        for v in (native, dummy):
            v.seed(7)
        np.testing.assert_array_equal(native.reset(), dummy.reset())
        rng = np.random.default_rng(0)
        dones_seen = 0
        for k in range(2 * 20 + 5):
            a = rng.uniform(-3, 3, (n, 1)).astype(np.float32)
            o1, r1, d1, i1 = native.step(a)
            o2, r2, d2, i2 = dummy.step(a)
            np.testing.assert_array_equal(o1, o2)
            np.testing.assert_array_equal(r1, r2)
            np.testing.assert_array_equal(d1, d2)
            for x, y in zip(i1, i2, strict=True):
                assert set(x) == set(y), k
                for key in y:
                    if key in ("terminal_observation", "safety_filter"):
                        continue
                    assert x[key] == y[key], (k, key)
                if "terminal_observation" in y:
                    np.testing.assert_array_equal(
                        x["terminal_observation"], y["terminal_observation"]
                    )
                if "safety_filter" in y:
                    for key, value in y["safety_filter"].items():
                        np.testing.assert_array_equal(x["safety_filter"][key], value)
            dones_seen += int(d1.sum())
        assert dones_seen == 2 * n
        assert native.get_attr("iteration") == dummy.get_attr("iteration")
    finally:
        native.close()
        dummy.close()

"""Wrapper tests: info, determinism, vector envs, pickling, comparators on PandaILC-v0."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env  # noqa: F401
from safety_filter import (
    ConfigurationError,
    DHICBFSafetyFilter,
    InvalidNominalError,
    SafetyFilterWrapper,
)
from safety_filter.comparators import OracleModelFactory
from safety_filter.paper import PaperFilterFactory

INFO_KEYS = {"nominal", "applied", "correction", "gamma", "active", "status", "fallback", "solver"}


def _run(env: gym.Env, steps: int, seed: int, policy: str = "random") -> list[dict]:
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    high = env.action_space.high
    out = []
    for _ in range(steps):
        a = rng.uniform(-high, high) if policy == "random" else high.copy()
        _, _, _, _, info = env.step(a)
        out.append(info)
    return out


def test_info_and_box():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0"))
    infos = _run(env, 50, 0)
    sf = infos[-1]["safety_filter"]
    assert INFO_KEYS <= set(sf)
    assert sf["gamma"].shape == (3, 2, 1)
    for info in infos:
        u = info["safety_filter"]["applied"]
        # (Not |u| <= 0.7: the filter clamps its output into the box whatever it computed.)
        assert np.isfinite(u).all()
        np.testing.assert_allclose(
            info["safety_filter"]["correction"], u - info["safety_filter"]["nominal"]
        )
    # The random in-box nominals far from the bound pass untouched on every unconstrained step.
    free = [i["safety_filter"] for i in infos if i["safety_filter"]["status"] == "unconstrained"]
    assert free
    for sf_k in free:
        np.testing.assert_array_equal(sf_k["applied"], sf_k["nominal"])
    stats = env.timing_stats()
    assert stats["count"] == 50 and stats["median_us"] > 0
    assert "time" not in str(sorted(sf))  # no wall-clock timing in info


def test_determinism_identical_infos():
    a = _run(DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="two_sided")), 300, 7)
    b = _run(DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="two_sided")), 300, 7)
    for ia, ib in zip(a, b, strict=True):
        for key, val in ia["safety_filter"].items():
            np.testing.assert_array_equal(val, ib["safety_filter"][key])
        assert ia["violation"] == ib["violation"]


def test_conflict_at_start_bang_bang_stays_safe():
    # Bound 1 mrad above the start, nominal full torque toward it: the filter must hold it.
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="conflict_at_start"))
    infos = _run(env, 1500, 0, policy="bang")
    assert max(i["violation"] for i in infos) < 1e-4
    assert any(i["safety_filter"]["active"].any() for i in infos)


def test_non_box_action_space_rejected():
    env = gym.make("CartPole-v1")
    with pytest.raises(ConfigurationError, match="Box"):
        DHICBFSafetyFilter(env)


def test_bad_option_fails_at_construction():
    with pytest.raises(ConfigurationError, match="valid readings"):
        DHICBFSafetyFilter(gym.make("PandaILC-v0"), reading="nope")


@pytest.mark.parametrize("reading", [None, "time"])
@pytest.mark.parametrize("option", ["upper_bound", "torque_limit", "measurement_noise"])
def test_an_env_option_given_to_the_filter_says_where_it_goes(reading, option):
    with pytest.raises(ConfigurationError) as err:
        DHICBFSafetyFilter(gym.make("PandaILC-v0"), reading=reading, **{option: 0.3})
    msg = str(err.value)
    assert f"{option!r} is an option of the env" in msg
    assert f'gym.make("PandaILC-v0", {option}=...)' in msg
    # and it lists what the filter does take
    assert ("braking_fraction" if reading is None else "ppd_options") in msg


def test_a_misspelt_filter_option_gets_the_closest_and_the_valid_ones():
    with pytest.raises(ConfigurationError) as err:
        DHICBFSafetyFilter(gym.make("PandaILC-v0"), braking_fractoin=0.5)
    msg = str(err.value)
    assert "no option 'braking_fractoin'; did you mean 'braking_fraction'?" in msg
    assert "look_ahead" in msg and "backend" in msg


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (
            np.zeros(7),
            r"action must have shape \(1,\) \(torques in N·m for joint 1\), got shape \(7,\)",
        ),
        (np.zeros((1, 2)), r"action must have shape \(1,\).*got shape \(1, 2\)"),
        (np.array([np.nan]), r"^action must be finite"),
        ("x", r"^action must be 1 real numbers"),
    ],
)
def test_a_bad_action_behind_the_filter_is_named_as_the_callers_action(action, match):
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0"))
    env.reset(seed=0)
    with pytest.raises(InvalidNominalError, match=match) as err:
        env.step(action)
    assert "nominal" not in str(err.value) and "nothing was applied" in str(err.value)
    assert env.unwrapped.step_index == 0  # nothing reached the env
    env.step(np.zeros(1))  # and the iteration goes on
    assert env.unwrapped.step_index == 1


def test_a_bad_action_on_several_joints_names_them():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="multi_joint"))
    env.reset(seed=0)
    with pytest.raises(
        InvalidNominalError,
        match=r"\(2,\) \(torques in N·m for joints \(1, 4\)\), got shape \(7,\)",
    ):
        env.step(np.zeros(7))


def _bang_infos(env: gym.Env, steps: int) -> list[dict]:
    out = []
    for _ in range(steps):
        _, _, _, _, info = env.step(np.array([0.7], dtype=np.float32))
        out.append(info)
    return out


def test_pickle_roundtrip_before_and_after_reset():
    # A pickled wrapper (before the core exists, and mid-iteration) runs the same filter: the
    # applied inputs of a seeded bang-bang iteration match the original's exactly.
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="conflict_at_start", duration=0.5))
    env2 = pickle.loads(pickle.dumps(env))
    env.reset(seed=0)
    ref = [i["safety_filter"]["applied"] for i in _bang_infos(env, 500)]
    env.reset(seed=0)
    _bang_infos(env, 100)
    env3 = pickle.loads(pickle.dumps(env))
    rest = [i["safety_filter"]["applied"] for i in _bang_infos(env3, 400)]
    np.testing.assert_array_equal(np.array(rest), np.array(ref[100:]))
    env2.reset(seed=0)
    again = [i["safety_filter"]["applied"] for i in _bang_infos(env2, 500)]
    np.testing.assert_array_equal(np.array(again), np.array(ref))
    assert np.abs(np.array(ref) - 0.7).max() > 0.1  # the filter acted (not a pass-through)
    assert env3.timing_stats()["count"] == 400


def test_make_vec_with_wrapper():
    # Each sub-env of a vector env gets its own filter, identical to a single wrapped env.
    envs = gym.make_vec(
        "PandaILC-v0",
        num_envs=2,
        vectorization_mode="sync",
        wrappers=[DHICBFSafetyFilter],
        scenario="conflict_at_start",
    )
    single = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="conflict_at_start"))
    envs.reset(seed=0)
    single.reset(seed=0)
    for _ in range(300):
        _, _, _, _, infos = envs.step(np.full((2, 1), 0.7, dtype=np.float32))
        _, _, _, _, info = single.step(np.array([0.7], dtype=np.float32))
    applied = np.asarray(infos["safety_filter"]["applied"]).reshape(2)
    assert applied == pytest.approx(np.full(2, info["safety_filter"]["applied"][0]), abs=1e-12)
    assert applied[0] < 0.7 - 1e-3  # braking at the bound
    envs.close()


def test_env_receives_exactly_the_applied_action():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="conflict_at_start", duration=1.0))
    env.reset(seed=0)
    infos = _bang_infos(env, env.unwrapped.horizon)
    applied = np.array([i["safety_filter"]["applied"] for i in infos])
    recorded = env.unwrapped.memory.last().input
    np.testing.assert_array_equal(recorded, applied.astype(recorded.dtype))
    assert np.ptp(applied) > 0.1


def test_filter_iteration_count_follows_the_env():
    # An abandoned episode is run again under the same index by the env: the filter drops it
    # too (no eq.-17 update on a partial run) and keeps the same count.
    env = DHICBFSafetyFilter(
        gym.make("PandaILC-v0", scenario="two_sided", duration=0.05), reading="iteration"
    )
    env.reset(seed=0)
    _bang_infos(env, 50)  # iteration 0 complete
    for partial in (10, 20):
        env.reset()
        _bang_infos(env, partial)  # iteration 1 abandoned
        assert env.core.iteration == env.unwrapped.iteration == 1
    psi_before = env.core.iteration_model.ppd.psi.copy()
    y_stored = env.core.recorded_iterations
    env.reset()
    assert env.core.iteration == env.unwrapped.iteration == 1
    assert env.core.recorded_iterations == y_stored == 1  # only iteration 0 was stored
    np.testing.assert_array_equal(env.core.iteration_model.ppd.psi, psi_before)
    assert "episode_metrics" in _bang_infos(env, 50)[-1]  # iteration 1 complete
    assert not np.array_equal(env.core.iteration_model.ppd.psi, psi_before)  # eq. 17 ran
    env.reset()
    assert env.core.iteration == env.unwrapped.iteration == 2


def test_timing_buffer_is_bounded():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", duration=0.05))
    env.TIMING_WINDOW = 30  # instance override: the ring is rebuilt at construction only
    env._times = np.zeros(30)
    env.reset(seed=0)
    for _ in range(3):
        _bang_infos(env, 50)
        env.reset()
    st = env.timing_stats()
    assert st["count"] == 150 and env._times.size == 30 and st["median_us"] > 0


def test_sb3_dummy_vec_env():
    vec = pytest.importorskip("stable_baselines3.common.vec_env")
    venv = vec.DummyVecEnv([lambda: DHICBFSafetyFilter(gym.make("PandaILC-v0"))] * 2)
    venv.reset()
    for _ in range(5):
        _, _, _, infos = venv.step(np.full((2, 1), 0.7, dtype=np.float32))
    assert all("safety_filter" in i for i in infos)
    # Each sub-env's filter got the action sent through the vector env (its applied torque is
    # clamped into the box by the filter itself, so that is not what is checked).
    for i in infos:
        np.testing.assert_allclose(i["safety_filter"]["nominal"], [0.7], rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "factory", [PaperFilterFactory(il_cbf=True), OracleModelFactory()], ids=["ilcbf", "oracle"]
)
def test_comparators_wrap_the_same_way(factory):
    # Full torque into the bound that starts 1 mrad above the joint: each comparator acts
    # (its applied input differs from the nominal), stays in the box, and the env receives it.
    env = SafetyFilterWrapper(
        gym.make("PandaILC-v0", scenario="conflict_at_start", duration=0.3), factory
    )
    env.reset(seed=0)
    infos = _bang_infos(env, env.unwrapped.horizon)
    applied = np.array([i["safety_filter"]["applied"] for i in infos])
    assert np.abs(applied - 0.7).max() > 0.1
    # The env recorded exactly the comparator's torques: so the env did not have to clip them
    # (a check on the comparator's output, unlike |applied| <= 0.7, which its clamp gives).
    np.testing.assert_array_equal(env.unwrapped.memory.last().input, applied.astype(np.float64))


def test_comparator_factories_validate_at_construction():
    with pytest.raises(ConfigurationError, match="valid: eta, mu, phi, psi_initial"):
        PaperFilterFactory(il_cbf=True, ppd_options={"etaa": 0.5})
    with pytest.raises(ConfigurationError, match="positive constant"):
        PaperFilterFactory(il_cbf=True, alpha=-1.0)
    with pytest.raises(ConfigurationError, match="unknown reading"):
        PaperFilterFactory(reading="nope")
    with pytest.raises(ConfigurationError, match="valid: gain_range"):
        OracleModelFactory(delta=0.0)


def test_oracle_is_safe_under_bang_bang():
    env = SafetyFilterWrapper(
        gym.make("PandaILC-v0", scenario="conflict_at_start"), OracleModelFactory()
    )
    infos = _run(env, 1000, 0, policy="bang")
    assert max(i["violation"] for i in infos) < 1e-4
    assert any(i["safety_filter"]["active"].any() for i in infos)


def test_full_iteration_pass_through_without_conflict():
    # PD tracking under a bound it never approaches: once the filter has identified the joint
    # (the first iteration starts from the wide prior and may brake early), it changes nothing.
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="no_conflict", duration=3.0))
    lay, task = env.unwrapped.observation_layout, env.unwrapped.task
    worst = []
    for seed in (0, None):
        obs, _ = env.reset(seed=seed)
        w = 0.0
        for k in range(env.unwrapped.horizon):
            a = 20.0 * (task.reference[k] - obs[lay["q"]]) - 2.0 * obs[lay["qd"]]
            obs, _, _, trunc, info = env.step(np.clip(a, -0.7, 0.7))
            w = max(w, float(np.abs(info["safety_filter"]["correction"]).max()))
        worst.append(w)
    assert trunc and env.core.estimate.identified.all() and worst[1] <= 1e-9


def test_reset_mid_iteration_and_next_iteration():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="two_sided", duration=0.05))
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([0.7], dtype=np.float32))
    env.reset()  # abandoned mid-way: the same iteration index runs again
    core = env.core
    for _ in range(50):
        _, _, _, trunc, info = env.step(np.array([0.7], dtype=np.float32))
    assert trunc and info["iteration"] == 0
    env.reset()  # next iteration: same core (it keeps what it identified)
    assert env.core is core and env.unwrapped.iteration == 1
    env.reset(seed=1)  # new trial: a fresh core
    assert env.core is not core

"""Vectorised PandaILC-v0 (gymnasium and SB3): each episode is one iteration, advanced once."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env

EPISODES = 3
T = 50  # duration 0.05 s at 1 kHz


@pytest.mark.parametrize("mode", ["sync", "async", "vector_entry_point"])
def test_gym_make_vec_advances_the_iteration_once_per_episode(mode: str) -> None:
    envs = gym.make_vec("PandaILC-v0", num_envs=2, vectorization_mode=mode, duration=0.05)
    try:
        envs.reset(seed=[0, 1])
        ended: list[list[int]] = [[], []]
        # Autoreset NEXT_STEP: the step after a truncation is the reset of the next iteration.
        for _ in range(EPISODES * (T + 1) - 1):
            _, _, terminated, truncated, info = envs.step(np.full((2, 1), 0.1, dtype=np.float32))
            assert not terminated.any()
            for i in np.flatnonzero(truncated):
                ended[i].append(int(info["iteration"][i]))
                assert info["_episode_metrics"][i]
        assert ended == [[0, 1, 2], [0, 1, 2]]
        assert list(envs.get_attr("iteration")) == [EPISODES - 1] * 2
        memories = envs.get_attr("memory")
        assert [[r.iteration for r in m] for m in memories] == [[0, 1, 2]] * 2
    finally:
        envs.close()


@pytest.mark.parametrize("kind", ["dummy", "subproc"])
def test_sb3_vec_envs_advance_the_iteration_once_per_episode(kind: str) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [lambda: panda_ilc_env.PandaILCEnv(duration=0.05) for _ in range(2)]
    venv = DummyVecEnv(fns) if kind == "dummy" else SubprocVecEnv(fns)
    try:
        venv.seed(0)
        venv.reset()
        ended: list[list[int]] = [[], []]
        got: list[np.ndarray] = []
        # SB3 resets a finished env inside the same step: T steps per iteration.
        for _ in range(EPISODES * T):
            _, rewards, dones, infos = venv.step(np.full((2, 1), 0.1, dtype=np.float32))
            got.append(rewards)
            for i in np.flatnonzero(dones):
                ended[i].append(infos[i]["iteration"])
                assert infos[i]["TimeLimit.truncated"]
                assert set(infos[i]["episode_metrics"]) == set(panda_ilc_env.METRIC_KEYS)
        assert ended == [[0, 1, 2], [0, 1, 2]]
        # Each sub-env's rewards are those of a plain env run alone (no noise: seed-independent).
        alone = panda_ilc_env.PandaILCEnv(duration=0.05)
        alone.reset(seed=0)
        want = []
        for it in range(EPISODES):
            if it:
                alone.reset()
            for _ in range(T):
                want.append(alone.step(np.full(1, 0.1, dtype=np.float32))[1])
        np.testing.assert_allclose(
            np.asarray(got), np.repeat(np.asarray(want)[:, None], 2, 1), rtol=1e-6
        )
        # After the last done the next iteration (3) has already been started by the auto-reset.
        assert venv.get_attr("iteration") == [EPISODES, EPISODES]
        assert venv.get_attr("step_index") == [0, 0]
    finally:
        venv.close()


# ---------------------------------------------------------------- the native vector env
NOISY = {"duration": 0.05, "measurement_noise": 1e-4, "initial_state_noise": 1e-3}


def _same(a: object, b: object, where: str) -> None:
    """Equal values of the same types, recursively (arrays: dtype, shape and entries)."""
    if isinstance(b, dict):
        assert isinstance(a, dict) and set(a) == set(b), (where, sorted(a), sorted(b))  # type: ignore[arg-type]
        for k in b:
            _same(a[k], b[k], f"{where}.{k}")  # type: ignore[index]
    elif isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, (
            where, getattr(a, "dtype", type(a)), b.dtype,
        )  # fmt: skip
        if b.dtype == object:
            for x, y in zip(a, b, strict=True):
                _same(x, y, where + "[]")
        else:
            np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert type(a) is type(b) and a == b, (where, a, b)


def _by_hand(n: int, kwargs: dict, filtered: bool, steps: int, actions: np.ndarray) -> list:
    """N single envs stepped by hand with gymnasium's NEXT_STEP autoreset; per step the
    observations, rewards, flags and each env's info."""
    from safety_filter import DHICBFSafetyFilter

    envs = []
    for _ in range(n):
        env = panda_ilc_env.PandaILCEnv(**kwargs)
        envs.append(DHICBFSafetyFilter(env) if filtered else env)
    out = []
    first = [e.reset(seed=i) for i, e in enumerate(envs)]
    out.append(([o for o, _ in first], [info for _, info in first]))
    ended = [False] * n
    for k in range(steps):
        step = []
        for i, env in enumerate(envs):
            if ended[i]:
                o, info = env.reset()
                step.append((o, 0.0, False, False, info))
            else:
                step.append(env.step(actions[k, i]))
        ended = [s[2] or s[3] for s in step]
        out.append(step)
    return out


@pytest.mark.parametrize("filtered", [False, True], ids=["plain", "filtered"])
def test_native_vector_env_equals_n_envs_stepped_by_hand(filtered: bool) -> None:
    """gym.make_vec's default for PandaILC-v0 is the native vector env; three iterations of
    four noisy envs (each its own seed, each behind its own filter) give the observations,
    rewards, flags and infos of four single envs stepped by hand with NEXT_STEP autoreset, the
    infos batched as SyncVectorEnv batches them (key arrays and ``_key`` masks)."""
    from panda_ilc_env.vector import PandaILCVectorEnv

    n, steps = 4, EPISODES * (T + 1) - 1
    actions = np.random.default_rng(1).uniform(-3, 3, (steps, n, 1)).astype(np.float32)
    venv = gym.make_vec("PandaILC-v0", num_envs=n, safety_filter=filtered, **NOISY)
    assert isinstance(venv.unwrapped, PandaILCVectorEnv)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    ref = _by_hand(n, NOISY, filtered, steps, actions)
    batcher = gym.vector.SyncVectorEnv([lambda: panda_ilc_env.PandaILCEnv(**NOISY)] * n)
    try:
        obs, info = venv.reset(seed=0)
        np.testing.assert_array_equal(obs, np.stack(ref[0][0]))
        want_info: dict = {}
        for i, x in enumerate(ref[0][1]):
            want_info = batcher._add_info(want_info, x, i)
        _same(info, want_info, "reset info")
        ends = 0
        for k in range(steps):
            obs, rew, term, trunc, info = venv.step(actions[k])
            want = ref[k + 1]
            np.testing.assert_array_equal(obs, np.stack([s[0] for s in want]))
            np.testing.assert_array_equal(rew, np.array([s[1] for s in want], dtype=np.float64))
            np.testing.assert_array_equal(term, [s[2] for s in want])
            np.testing.assert_array_equal(trunc, [s[3] for s in want])
            want_info = {}
            for i, s in enumerate(want):
                want_info = batcher._add_info(want_info, s[4], i)
            _same(info, want_info, f"step {k} info")
            ends += int(trunc.sum())
        assert ends == n * EPISODES
        if filtered:
            assert info["safety_filter"]["applied"].shape == (n, 1)
        assert list(venv.get_attr("iteration")) == [EPISODES - 1] * n
    finally:
        venv.close()
        batcher.close()


def test_native_vector_env_same_step_autoreset_matches_sync_vector_env() -> None:
    """SAME_STEP: the ended envs reset in the step, their last observation and info in
    ``final_obs`` / ``final_info``, as SyncVectorEnv gives them."""
    from panda_ilc_env.vector import PandaILCVectorEnv

    n = 3
    kw = {"duration": 0.02, "measurement_noise": 1e-4}
    native = PandaILCVectorEnv(n, autoreset_mode="SameStep", **kw)
    sync = gym.vector.SyncVectorEnv(
        [lambda: panda_ilc_env.PandaILCEnv(**kw)] * n,
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    try:
        a, _ = native.reset(seed=5)
        b, _ = sync.reset(seed=5)
        np.testing.assert_array_equal(a, b)
        rng = np.random.default_rng(0)
        finals = 0
        for k in range(3 * 20 + 2):
            act = rng.uniform(-2, 2, (n, 1)).astype(np.float32)
            got, want = native.step(act), sync.step(act)
            for x, y, what in zip(
                got[:4], want[:4], ("obs", "reward", "term", "trunc"), strict=True
            ):
                np.testing.assert_array_equal(x, y, err_msg=f"{what} at {k}")
            _same(got[4], want[4], f"info at {k}")
            finals += int(got[4].get("_final_obs", np.zeros(n, bool)).sum())
        assert finals == 3 * n
    finally:
        native.close()
        sync.close()


def test_native_vector_env_disabled_autoreset_and_reset_mask() -> None:
    from panda_ilc_env.errors import InvalidOptionError
    from panda_ilc_env.vector import PandaILCVectorEnv

    venv = PandaILCVectorEnv(2, autoreset_mode="Disabled", duration=0.01)
    venv.reset(seed=0)
    for _ in range(10):
        _, _, _, trunc, _ = venv.step(np.zeros((2, 1), np.float32))
    assert trunc.all()
    with pytest.raises(InvalidOptionError, match="reset_mask"):
        venv.step(np.zeros((2, 1), np.float32))
    venv.reset(options={"reset_mask": np.array([True, True])})
    venv.step(np.zeros((2, 1), np.float32))
    assert list(venv.get_attr("iteration")) == [1, 1]
    venv.close()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_envs": 0}, "num_envs must be an integer >= 1"),
        ({"num_envs": 2, "safety_filter": "yes"}, "safety_filter must be"),
        ({"num_envs": 2, "autoreset_mode": "sometimes"}, "valid: NextStep, SameStep, Disabled"),
    ],
)
def test_native_vector_env_rejects_bad_options(kwargs: dict, match: str) -> None:
    from panda_ilc_env.errors import InvalidOptionError
    from panda_ilc_env.vector import PandaILCVectorEnv

    with pytest.raises(InvalidOptionError, match=match):
        PandaILCVectorEnv(**kwargs)


def test_native_vector_env_rejects_actions_of_the_wrong_batch() -> None:
    from panda_ilc_env.errors import InvalidOptionError

    venv = gym.make_vec("PandaILC-v0", num_envs=2, duration=0.01)
    venv.reset(seed=0)
    with pytest.raises(InvalidOptionError, match="expected actions for 2 envs"):
        venv.step(np.zeros((3, 1), np.float32))
    venv.close()


def test_batch_infos_equals_gymnasiums_merge_for_uneven_infos() -> None:
    """Keys missing in some envs, types that differ between envs, nested dicts, arrays, strings
    and np.bool_ (an object array in gymnasium): the same arrays and masks as _add_info."""
    from panda_ilc_env.vector import batch_infos

    infos = [
        {"a": 1, "b": np.array([1.0, 2.0]), "c": {"x": True, "y": "s"}, "d": np.bool_(True)},
        None,
        {"a": 2.7, "c": {"y": "t"}, "e": np.float32(3.5), "d": np.bool_(False)},
        {"b": np.array([3.0, 4.0]), "a": 3, "c": {"x": False, "y": "u"}, "d": np.bool_(True)},
    ]
    ref = gym.vector.SyncVectorEnv([lambda: panda_ilc_env.PandaILCEnv(duration=0.01)] * 4)
    want: dict = {}
    for i, info in enumerate(infos):
        if info is not None:
            want = ref._add_info(want, info, i)
    _same(batch_infos(infos, 4), want, "uneven")
    same = [{"a": i, "v": float(i), "s": str(i), "z": np.arange(2) + i} for i in range(4)]
    same[2]["v"] = 2  # an int where the first env gave a float: cast, as gymnasium assigns it
    want = {}
    for i, info in enumerate(same):
        want = ref._add_info(want, info, i)
    _same(batch_infos(same, 4), want, "same keys")
    ref.close()

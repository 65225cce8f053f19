"""The compiled control step (DHICBFFilter(backend="numba")) against the Python backend: both run
the one source of the step (safety_filter.step.filter_step), so on the same plants and
iterations the applied torques, every record field and the filter's whole state (observer,
statistics, gains, gain interval, curves, record) are equal bit for bit, with identification
refits inside the iterations. The backend option itself is tested with and without numba."""

from __future__ import annotations

import pickle
import sys
import warnings
from typing import Any

import numpy as np
import pytest

from safety_filter import ConfigurationError, DHICBFFilter, SafetyFilterWarning
from safety_filter import backends as backends_module
from safety_filter import model as model_module
from safety_filter.testing import JointPlant, SensorModel

DT = 1e-3


# ---------------------------------------------------------------- the option (numba or not)
def test_backend_option_is_validated_and_reported():
    f = DHICBFFilter(1, DT, -1.0, 1.0, backend="python")
    assert f.backend == "python"
    with pytest.raises(AttributeError):
        f.backend = "numba"  # type: ignore[misc]
    with pytest.raises(ConfigurationError, match="unknown backend"):
        DHICBFFilter(1, DT, -1.0, 1.0, backend="cuda")  # type: ignore[arg-type]


def test_without_numba_numba_raises_naming_the_extra_and_auto_is_python(monkeypatch):
    monkeypatch.setattr(backends_module, "numba_available", lambda: False)
    with pytest.raises(ConfigurationError, match=r"panda-ilc\[fast\]"):
        DHICBFFilter(1, DT, -1.0, 1.0, backend="numba")
    assert DHICBFFilter(1, DT, -1.0, 1.0).backend == "python"


def test_a_numba_that_fails_to_import_is_an_error_or_the_reference(monkeypatch):
    """numba installed but broken (e.g. built for another numpy): "numba" is a configuration
    error saying why, "auto" warns and runs the reference."""
    monkeypatch.setattr(backends_module, "numba_available", lambda: True)
    monkeypatch.setitem(sys.modules, "numba", None)  # import raises ImportError
    with pytest.raises(ConfigurationError, match="fails"):
        DHICBFFilter(1, DT, -1.0, 1.0, backend="numba")
    with pytest.warns(SafetyFilterWarning, match="numba is installed but fails"):
        f = DHICBFFilter(1, DT, -1.0, 1.0)
    assert f.backend == "python"


# ---------------------------------------------------------------- parity (needs numba)
def _numba() -> Any:
    return pytest.importorskip(
        "numba", reason="the compiled backend needs the optional extra panda-ilc[fast] (numba)"
    )


def test_auto_picks_numba_when_installed():
    _numba()
    assert DHICBFFilter(1, DT, -1.0, 1.0).backend == "numba"


def _close(a: Any, b: Any, what: str) -> None:
    """Bit for bit: both backends run the same source."""
    np.testing.assert_array_equal(
        np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), err_msg=what
    )


def _same_records(rps: list[Any], rns: list[Any]) -> None:
    """_same_record on every step of a run, stacked (one comparison per field)."""
    for field in ("nominal", "applied", "correction", "gammas", "active"):
        a = np.stack([getattr(r, field) for r in rps])
        b = np.stack([getattr(r, field) for r in rns])
        if field == "active":
            assert b.dtype == np.bool_
            bad = np.flatnonzero((a != b).reshape(len(rps), -1).any(axis=1))
            assert bad.size == 0, f"active differs first at step {bad[:1]} of the run"
        else:
            assert np.array_equal(np.isnan(a), np.isnan(b)), f"NaN pattern of {field}"
            _close(a, b, field)
    for field in ("status", "fallback", "solver"):
        assert [getattr(r, field) for r in rps] == [getattr(r, field) for r in rns], field


def _plant(rng: np.random.Generator, n: int, delay: int, velocity: str) -> JointPlant:
    noise = float(rng.choice([0.0, 1e-6, 2e-5]))
    resolution = float(rng.choice([0.0, 1e-6, 1e-5]))
    return JointPlant(
        rng.uniform(0.3, 3.0, n),
        damping=rng.uniform(0.0, 0.2, n),
        friction=rng.uniform(0.0, 0.2, n),
        delay=delay,
        sensor=SensorModel(noise, resolution, velocity, velocity_noise=10 * noise),  # type: ignore[arg-type]
        seed=int(rng.integers(1 << 30)),
    )


def _snapshot(f: Any) -> dict[str, Any]:
    """Copies of the filter's whole step state (the arrays the step reads and writes) and of
    the model's plan inputs."""
    out = f.arrays.snapshot()
    for name in ("c_max", "c_min", "c_max_receding", "c_min_receding", "identified"):
        out[name] = np.array(getattr(f.model, name), dtype=np.float64)
    return out


def _trace(
    backend: str,
    plant: JointPlant,
    kwargs: dict[str, Any],
    upper: Any,
    lower: Any,
    steps: int,
    iterations: int,
    nominal: Any,
    abandon_at: int | None,
) -> dict[str, Any]:
    """Run one filter on a copy of ``plant``: every record, the model's lists every 97 steps
    and at the end of every iteration."""
    # the observer gains are cached per process, and whether a re-tune waits depends on what
    # the cache holds: each run starts from an empty cache, as in a fresh process
    model_module._GAINS.clear()
    plant = pickle.loads(pickle.dumps(plant))
    n = plant.n
    f = DHICBFFilter(n, DT, -0.7, 0.7, backend=backend, **kwargs)  # type: ignore[arg-type]
    assert f.backend == backend
    records, models, checks = [], [], []
    for it in range(iterations):
        plant.reset(np.zeros(n))
        y, v = plant.measure()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SafetyFilterWarning)
            f.start_iteration(upper, lower, position=y, velocity=v)
        checks.append([[c.safe for c in row] for row in f.start_checks])
        for k in range(steps):
            u, rec = f.filter(k, nominal(k, y), y, v)
            assert u is rec.applied
            records.append(rec)
            if k % 97 == 0:  # the state as it is between steps
                models.append(_snapshot(f))
            if abandon_at is not None and it == 0 and k == abandon_at:
                break
            plant.step(u)
            y, v = plant.measure()
        if abandon_at is not None and it == 0:
            f.abandon_iteration()
            continue
        f.observe_next(y)
        f.end_iteration()
        models.append(_snapshot(f))
    return {"filter": f, "records": records, "models": models, "checks": checks}


def _run_both(
    plant: JointPlant,
    kwargs: dict[str, Any],
    upper: Any,
    lower: Any,
    steps: int,
    iterations: int,
    nominal: Any,
    abandon_at: int | None = None,
) -> dict[str, Any]:
    """Run the reference and the kernel on the same plant and compare every step."""
    args = (plant, kwargs, upper, lower, steps, iterations, nominal, abandon_at)
    tp, tn = _trace("python", *args), _trace("numba", *args)
    assert len(tp["records"]) == len(tn["records"]) > 0
    _same_records(tp["records"], tn["records"])
    assert len(tp["models"]) == len(tn["models"])
    for i, (mp, mn) in enumerate(zip(tp["models"], tn["models"], strict=True)):
        for name in mp:
            _close(mp[name], mn[name], f"{name}, snapshot {i}")
    assert tp["checks"] == tn["checks"]
    fp, fn = tp["filter"], tn["filter"]
    assert fp.model.delay == fn.model.delay
    assert np.array_equal(fp.model.identified, fn.model.identified)
    ep, en = fp.estimate, fn.estimate
    for field in ep._fields:
        _close(getattr(ep, field), getattr(en, field), f"estimate.{field}")
    assert fp.infeasible_steps == fn.infeasible_steps
    assert fp.iteration == fn.iteration
    return {"python": fp, "numba": fn, "statuses": {r.status for r in tn["records"]}}


CASES = [
    # (seed, joints, plant delay, velocity report, two-sided, moving bound, filter input delay)
    (0, 1, 0, "measured", False, False, "auto"),
    (1, 1, 1, "difference", True, False, "auto"),
    (2, 1, 2, "none", False, True, 2),
    (3, 1, 3, "measured", True, True, 3),
    (4, 7, 0, "measured", True, False, "auto"),
    (5, 7, 1, "none", False, True, 1),
    (6, 7, 2, "difference", True, True, "auto"),
    (7, 7, 3, "measured", False, False, 3),
]


@pytest.mark.parametrize(
    ("seed", "n", "delay", "velocity", "two_sided", "moving", "input_delay"), CASES
)
def test_kernel_matches_reference_on_random_plants(
    seed, n, delay, velocity, two_sided, moving, input_delay
):
    _numba()
    rng = np.random.default_rng(seed)
    plant = _plant(rng, n, delay, velocity)
    steps = 2000
    t = np.arange(steps + 1)[:, None] * DT
    gap = rng.uniform(0.1, 0.4, n)
    upper = np.broadcast_to(gap, (steps + 1, n)).copy()
    if moving:  # a bound that moves in, so the look-ahead envelope differs from it
        upper = np.maximum(upper - 0.1 * np.clip(t - 0.5, 0.0, None), 0.5 * gap)
    lower = -np.broadcast_to(gap, (steps + 1, n)) if two_sided else None
    period = int(rng.integers(150, 300))
    level = rng.uniform(0.5, 1.0, n)

    def nominal(k: int, y: Any) -> Any:
        return level if (k // period) % 2 == 0 else -0.8 * level

    r = _run_both(
        plant,
        {"input_delay": input_delay, "refit_interval": 400, "max_input_delay": 3},
        upper,
        lower,
        steps,
        3,
        nominal,
    )
    # the comparison covered identification runs and binding rows (else it proved little)
    assert len(r["numba"].model.last_fit) == n
    assert "optimal" in r["statuses"]


@pytest.mark.parametrize("n", [1, 3])
def test_kernel_matches_reference_when_identification_changes_the_plan(n):
    """Identified inside the first iteration (a partial refit re-plans mid-way) and after it."""
    _numba()
    plant = JointPlant(
        np.linspace(0.63, 1.5, n),
        damping=0.1,
        friction=0.05,
        sensor=SensorModel(1e-6, 0.0, "measured", 1e-5),
    )

    def nominal(k: int, y: Any) -> Any:
        return np.full(n, 0.7 if (k // 300) % 2 == 0 else -0.21)

    r = _run_both(plant, {}, np.full((3001, n), 0.5), None, 3000, 2, nominal)
    fp, fn = r["python"], r["numba"]
    assert all(fn.model.identified)
    assert fn.estimate.capacity[0, 0] > 5 * 0.07  # the plan grew from the prior's
    assert np.array_equal(fp.estimate.b_low, fn.estimate.b_low)


def test_kernel_matches_reference_through_conflict_abandon_and_constant_bounds():
    """An infeasible start (the fallback), a partial iteration abandoned, constant bounds."""
    _numba()
    plant = JointPlant(
        np.array([1.0, 0.5]),
        damping=0.05,
        friction=np.array([0.0, 0.3]),
        delay=1,
        sensor=SensorModel(1e-5, 0.0, "measured", 1e-4),
        seed=3,
    )

    def nominal(k: int, y: Any) -> Any:
        return np.array([0.7, -0.7]) if (k // 150) % 2 == 0 else np.array([-0.7, 0.7])

    r = _run_both(
        plant,
        {"refit_interval": 250},
        np.array([0.02, 0.05]),
        np.array([-0.01, -0.05]),
        1000,
        3,
        nominal,
        abandon_at=400,
    )
    assert r["numba"].iteration == 1  # the abandoned one is not counted


def test_a_model_that_writes_the_state_runs_on_both_backends():
    """A model that fills the state before each step (observes = False, as the oracle) gives
    the same records on both backends."""
    _numba()
    from safety_filter.state import StepResult

    class Scripted:
        observes = False
        delay = 0

        def __init__(self, n: int) -> None:
            self.n = n
            z = np.zeros(n)
            self.c_max, self.c_min, self.c_max_receding, self.c_min_receding = z, z, z, z
            self.k = 0

        def bind(self, arrays: Any) -> None:
            self.arrays = arrays
            st = arrays.joint
            st.b[:], st.b_low[:], st.b_high[:] = 1.0, 0.8, 1.2

        def start_iteration(self, record_length: int) -> None:
            self.k = 0

        def before_step(self, has_velocity: bool) -> None:
            st = self.arrays.joint
            st.q[:] = 1e-4 * self.k * np.arange(1, self.n + 1)
            st.v[:] = 0.1
            st.a[:] = 0.0
            st.margin_q[:] = 1e-5
            self.k += 1

        def after_step(self, result: StepResult) -> bool:
            return False

        def observe_next(self, ys: Any) -> None: ...

        def end_iteration(self) -> bool:
            return False

        def abandon_iteration(self) -> None: ...

        def summary(self) -> dict[str, Any]:
            return {}

    recs = {}
    for backend in ("python", "numba"):
        f = DHICBFFilter(2, DT, -0.7, 0.7, model=Scripted(2), backend=backend)
        f.start_iteration(0.05, -0.05)
        recs[backend] = [f.filter(k, np.array([0.5, -0.5]), np.zeros(2))[1] for k in range(400)]
    _same_records(recs["python"], recs["numba"])
    assert "optimal" in {r.status for r in recs["numba"]}


def test_wrapper_on_the_env_matches():
    """DHICBFSafetyFilter(env, backend=...): the same info on PandaILC-v0 (seven joints)."""
    _numba()
    import gymnasium as gym

    import panda_ilc_env  # noqa: F401
    from safety_filter import DHICBFSafetyFilter

    infos = {}
    for backend in ("python", "numba"):
        env = DHICBFSafetyFilter(
            gym.make("PandaILC-v0", scenario="seven_joints", duration=0.3), backend=backend
        )
        assert env.core is None or env.core.backend == backend
        env.reset(seed=0)
        assert env.core.backend == backend
        rows = []
        for it in range(2):
            if it:
                env.reset()
            done = False
            while not done:
                _, _, term, trunc, info = env.step(np.full(7, 5.0))
                rows.append(info["safety_filter"])
                done = term or trunc
        infos[backend] = rows
        env.close()
    assert len(infos["python"]) == len(infos["numba"]) > 0
    for k, (a, b) in enumerate(zip(infos["python"], infos["numba"], strict=True)):
        for key in ("nominal", "applied", "correction", "gamma"):
            _close(a[key], b[key], f"{key} at {k}")
        assert np.array_equal(a["active"], b["active"])
        assert (a["status"], a["fallback"]) == (b["status"], b["fallback"])


def test_a_replan_hands_new_gains_to_the_kernel():
    """A re-plan whose envelopes are reused (constant bound) still moves the kernel's gains."""
    _numba()
    gammas: dict[str, Any] = {}
    for backend, change in (("python", True), ("numba", True), ("numba", False)):
        model_module._GAINS.clear()
        f = DHICBFFilter(1, DT, -0.7, 0.7, backend=backend)  # type: ignore[arg-type]
        f.start_iteration(0.3, None)
        f.filter(0, np.array([0.7]), np.zeros(1))
        if change:  # as an identification would
            st = f.arrays.joint
            st.b_low[0], st.b_high[0] = 2.0, 2.5
            f._plan()
        gammas[f"{backend} {change}"] = np.array(
            [f.filter(k, np.array([0.7]), np.array([1e-3 * k]))[1].gammas for k in range(1, 20)]
        )
    _close(gammas["python True"], gammas["numba True"], "gammas after the re-plan")
    assert not np.allclose(gammas["numba True"], gammas["numba False"], equal_nan=True)


def test_a_pickled_filter_continues_the_iteration_identically():
    """Vector envs and sweeps pickle the filter: the copy carries the kernel's arrays."""
    _numba()
    f = DHICBFFilter(2, DT, -0.7, 0.7, backend="numba", input_delay=1)
    f.start_iteration(np.array([0.05, 0.2]), -0.2)
    rng = np.random.default_rng(1)
    for k in range(150):
        f.filter(k, np.array([0.7, -0.7]), 1e-4 * rng.standard_normal(2) + 1e-4 * k)
    g = pickle.loads(pickle.dumps(f))
    assert g.backend == "numba"
    for k in range(150, 400):
        y = 1e-4 * rng.standard_normal(2) + 1e-4 * k
        _, rf = f.filter(k, np.array([0.7, -0.7]), y)
        _, rg = g.filter(k, np.array([0.7, -0.7]), y)
        np.testing.assert_array_equal(rf.gammas, rg.gammas)
        np.testing.assert_array_equal(rf.applied, rg.applied)
    sf, sg = f.arrays.snapshot(), g.arrays.snapshot()
    for name in sf:
        np.testing.assert_array_equal(sf[name], sg[name], err_msg=name)
    assert np.shares_memory(g.arrays.joint.q, g.arrays.block)  # the views are the copy's own


def test_velocity_source_switching_across_iterations_matches():
    """Velocities in one iteration, none then some in the next (the histories restart)."""
    _numba()
    out = {}
    for backend in ("python", "numba"):
        model_module._GAINS.clear()
        f = DHICBFFilter(2, DT, -0.7, 0.7, backend=backend)  # type: ignore[arg-type]
        rng = np.random.default_rng(2)
        recs = []
        for it in range(2):
            f.start_iteration(0.1, -0.1)
            for k in range(400):
                y = 1e-5 * rng.standard_normal(2) + 2e-3 * np.sin(0.01 * k + it)
                with_v = it == 0 or k >= 200
                v = 2e-3 * np.cos(0.01 * k + it) * 10.0 + 1e-4 * rng.standard_normal(2)
                recs.append(f.filter(k, np.array([0.5, -0.5]), y, v if with_v else None)[1])
            f.end_iteration()
        out[backend] = (recs, _snapshot(f))
    _same_records(out["python"][0], out["numba"][0])
    for name, value in out["python"][1].items():
        _close(value, out["numba"][1][name], f"model.{name}")


def test_the_state_views_cover_the_block_once():
    """Every row of the state block belongs to exactly one named view (the layout is written
    once, in joint_views)."""
    from safety_filter.state import N_JOINT_ROWS, joint_views

    block = np.zeros((N_JOINT_ROWS, 3))
    owner = np.zeros(N_JOINT_ROWS, dtype=int)
    for view in joint_views(block):
        assert np.shares_memory(view, block)
        rows = np.atleast_2d(view)
        for r in rows:
            i = (r.__array_interface__["data"][0] - block.__array_interface__["data"][0]) // (
                block.strides[0]
            )
            owner[i] += 1
    assert (owner == 1).all(), owner

"""The default filter (safety_filter.core.DHICBFFilter): safety on random plants and sensors,
bad input, the look-ahead, the start check, the gymnasium/MuJoCo-free core."""

from __future__ import annotations

import ast
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import panda_ilc_env  # noqa: F401
from safety_filter import (
    ConfigurationError,
    DHICBFFilter,
    DHICBFSafetyFilter,
    InvalidMeasurementError,
    InvalidNominalError,
    SafetyFilterWarning,
)
from safety_filter.envelope import check_start, upper_envelope
from safety_filter.estimation import identify_gain, observer_gains
from safety_filter.testing import JointPlant, SensorModel, run_filtered

DT = 1e-3
ROOT = Path(__file__).resolve().parents[1]


def _push(level: float):
    return lambda k, y, v: np.full(y.shape, level)


def _square(level: float, period: int):
    return lambda k, y, v: np.full(y.shape, level if (k // period) % 2 == 0 else -0.3 * level)


@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)
@given(
    inertia=st.floats(0.1, 10.0),
    friction_frac=st.sampled_from([0.0, 0.2, 0.6, 1.3]),
    noise=st.sampled_from([0.0, 1e-6, 2e-5, 1e-4]),
    resolution=st.sampled_from([0.0, 1e-6, 1e-5]),
    velocity=st.sampled_from(["measured", "difference", "none"]),
    delay=st.integers(0, 3),
    gap=st.floats(0.02, 0.3),
    nominal=st.sampled_from(["push", "square"]),
)
def test_true_position_stays_inside_on_random_plants(
    inertia, friction_frac, noise, resolution, velocity, delay, gap, nominal
):
    """Whatever the inertia (0.1x-10x the 1 kg·m² the defaults centre on), dry friction (up to
    above the box), noise, encoder steps, velocity source and input delay: the TRUE position
    stays within 1e-4 rad + 3σ of the bound, in the first iteration and the next."""
    umax = 0.7
    plant = JointPlant(
        np.array([inertia]),
        damping=0.05,
        friction=friction_frac * umax,
        delay=delay,
        sensor=SensorModel(noise, resolution, velocity, velocity_noise=10 * noise),
        seed=1,
    )
    f = DHICBFFilter(1, DT, -umax, umax, input_delay=delay)
    steps = 2500
    nom = _push(umax) if nominal == "push" else _square(umax, 150)
    bound = np.full((steps + 1, 1), gap)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        r = run_filtered(plant, f, nom, bound, None, steps, np.zeros(1), iterations=2)
    worst = float((r["q"][:, :, 0] - gap).max())
    assert worst <= 1e-4 + 3 * noise + resolution, worst
    # a step the filter calls unconstrained forwards the nominal untouched, and it is not idle:
    # the push is corrected somewhere in every iteration
    free = r["unconstrained"]
    assert np.array_equal(r["u"][free], r["nominal"][free])
    assert (~free).any(axis=1).all()


def test_heavy_joint_with_a_large_box_is_safe_from_iteration_zero():
    """J = 8 kg·m², |u| <= 3 N·m (the default used to assume J = 1)."""
    plant = JointPlant(np.array([8.0]))
    f = DHICBFFilter(1, DT, -3.0, 3.0)
    r = run_filtered(plant, f, _push(3.0), np.full((4001, 1), 0.1), None, 4000, np.zeros(1))
    assert r["q"][0, :, 0].max() <= 0.1 + 1e-6


def test_fast_bound_is_met_by_staying_inside_early():
    """0.1 + 0.05 sin(4πt) falls at up to 7.9 rad/s², far above what the joint can follow: the
    look-ahead envelope keeps the joint under the falling bound."""
    steps = 3000
    t = np.arange(steps + 1) * DT
    bound = (0.1 + 0.05 * np.sin(4 * np.pi * t))[:, None]
    plant = JointPlant(np.array([0.63]))
    f = DHICBFFilter(1, DT, -0.7, 0.7)
    r = run_filtered(plant, f, _push(0.7), bound, None, steps, np.zeros(1), iterations=2)
    assert float((r["q"][:, :, 0] - bound[:, 0]).max()) <= 1e-6


def test_joint_that_cannot_move_is_not_a_numerical_problem():
    plant = JointPlant(np.array([1.0]), friction=5.0)
    f = DHICBFFilter(1, DT, -0.7, 0.7)
    r = run_filtered(plant, f, _push(0.7), np.full((1001, 1), 0.01), None, 1000, np.zeros(1))
    assert np.isfinite(r["u"]).all() and np.abs(r["q"]).max() == 0.0


def test_two_sided_and_seven_joints_stay_inside():
    n = 7
    rng = np.random.default_rng(0)
    plant = JointPlant(rng.uniform(0.05, 5.0, n), friction=0.05, sensor=SensorModel(1e-6))
    f = DHICBFFilter(n, DT, -0.7, 0.7)
    steps = 2000

    def nom(k, y, v):
        return 0.7 * np.sign(np.sin(k / 200.0 + np.arange(n)))

    up, lo = np.full((steps + 1, n), 0.05), np.full((steps + 1, n), -0.05)
    r = run_filtered(plant, f, nom, up, lo, steps, np.zeros(n))
    q = r["q"][0]
    assert q.max() <= 0.05 + 1e-4 and q.min() >= -0.05 - 1e-4


def test_identification_learns_the_gain_and_the_capacity_grows():
    plant = JointPlant(np.array([0.63]), damping=0.1, friction=0.05)
    f = DHICBFFilter(1, DT, -0.7, 0.7)
    before = f.estimate
    run_filtered(plant, f, _square(0.7, 300), np.full((4001, 1), 0.5), None, 4000, np.zeros(1))
    after = f.estimate
    assert before.b_low[0] == pytest.approx(0.1) and not before.identified[0]
    assert after.identified[0]
    assert after.b_low[0] <= 1 / 0.63 <= after.b_high[0] * 1.05
    assert after.capacity[0, 0] > 5 * 0.07


def test_identification_is_not_biased_by_the_filters_own_corrections():
    """Closed loop with noise: the input depends on the noisy output (the filter's own case);
    the output-error fit still brackets the true gain."""
    rng = np.random.default_rng(3)
    b_true, sigma, T = 1.6, 2e-5, 10000
    q = v = 0.0
    y = np.zeros(T + 1)
    u = np.zeros(T)
    y[0] = rng.normal(0, sigma)
    for k in range(T):
        # a feedback on the noisy measurement, as a filter correcting the input would apply
        u[k] = np.clip(0.2 * np.sin(k * 3e-3) - 40.0 * (y[k] - 0.4 * np.sin(k * 1e-3)), -0.7, 0.7)
        v += DT * (b_true * u[k] + 0.1)
        q += DT * v
        y[k + 1] = q + rng.normal(0, sigma)
    fit = identify_gain([(y, u)], DT, noise=sigma)
    assert fit.windows >= 4
    assert abs(fit.b - b_true) <= 3 * fit.std + 0.05


def _friction_run(u: np.ndarray, v0: float, b: float = 1.6, friction: float = 0.4):
    """A joint with dry friction (N·m) under inputs u from velocity v0: (y, u)."""
    q, v = 0.0, v0
    y = np.zeros(u.shape[0] + 1)
    for k in range(u.shape[0]):
        v += DT * b * (u[k] - friction * np.sign(v))
        q += DT * v
        y[k + 1] = q
    return y, u


def test_a_residual_seen_moving_one_way_is_mirrored_for_the_other():
    """Dry friction turns with the motion: from data moving up only, the residual the joint may
    meet moving down (friction pointing up) is not bounded by what was seen; the receding
    interval of that direction is the seen one mirrored."""
    k = np.arange(6000)
    u = 0.45 + 0.3 * np.sin(2 * np.pi * k / 700.0)  # always above the friction: moving up
    y, u = _friction_run(u, v0=0.05)
    assert np.all(np.diff(y) > 0)
    fit = identify_gain([(y, u)], DT)
    fa = 1.6 * 0.4  # friction as an acceleration (rad/s²)
    assert fit.windows >= 4 and abs(fit.b - 1.6) < 0.1
    assert fit.c_max < -0.5 * fa  # seen moving up: friction points down
    assert fit.c_min_receding <= -0.9 * fa  # moving up, away from a lower bound: the same
    assert fit.c_max_receding >= 0.9 * fa  # not seen: moving down, friction would point up


def test_each_direction_of_motion_gives_its_own_residual_interval():
    k = np.arange(12000)
    # a slow swing both ways, with excitation on top: windows of each direction
    u = 1.2 * np.sin(2 * np.pi * k / 4000.0) + 0.2 * np.sin(2 * np.pi * k / 230.0)
    y, u = _friction_run(u, v0=0.0)
    fit = identify_gain([(y, u)], DT, window=200)
    fa = 1.6 * 0.4
    # moving away from a bound, friction points back toward it
    assert fit.c_max_receding >= 0.9 * fa and fit.c_min_receding <= -0.9 * fa


@pytest.mark.parametrize(
    ("inertia", "umax", "friction", "freq"),
    [(1.0, 3.0, 2.4, 1.5), (1.6, 4.5, 3.8, 1.7), (0.5, 2.0, 1.6, 1.0), (2.0, 3.0, 2.5, 2.0)],
)
def test_a_friction_bound_joint_follows_a_falling_bound(
    inertia: float, umax: float, friction: float, freq: float
) -> None:
    """Dry friction at 0.8 of the box, pushed up into a sine bound: to follow the bound down the
    joint must move against friction it only ever saw pointing down. Planned with the residual
    seen moving up, this crossed by 5-30 mm; with the receding interval where the bound falls it
    stays within 2 mm (not within the fuzz's 1e-4 rad: what is left is open,
    docs/method_filter.md "Limits")."""
    steps = 2000
    t = np.arange(steps + 1) * DT
    plant = JointPlant(np.array([inertia]), damping=0.05, friction=friction, seed=0)
    up = (0.1 + 0.05 * np.sin(2 * np.pi * freq * t))[:, None]
    f = DHICBFFilter(1, DT, -umax, umax)
    r = run_filtered(
        plant, f, lambda k, y, v: np.full(1, umax), up, np.full((steps + 1, 1), -0.1), steps,
        np.zeros(1), iterations=3,
    )  # fmt: skip
    assert float((r["q"] - up[None]).max()) < 2e-3


def test_identification_refuses_a_constant_input():
    y = 0.5 * 1.6 * 0.2 * (np.arange(3001) * DT) ** 2
    fit = identify_gain([(y, np.full(3000, 0.2))], DT)
    assert np.isnan(fit.b)


def test_observer_gains_follow_the_noise():
    lo, hi = observer_gains(DT, 1e-6, 0.5), observer_gains(DT, 1e-4, 0.5)
    assert hi.std[0] > lo.std[0] and hi.std[1] > lo.std[1]
    assert hi.position[0] < lo.position[0]


def test_envelope_is_below_the_bound_and_followable():
    t = np.arange(2001) * DT
    w = 0.1 + 0.05 * np.sin(4 * np.pi * t)
    a = 0.5
    e = upper_envelope(w, a, DT)
    assert (e <= w + 1e-15).all()
    d2 = (e[2:] - 2 * e[1:-1] + e[:-2]) / DT**2
    assert d2.min() >= -a - 1e-6
    # a bound the joint can follow is its own envelope
    slow = 0.1 + 0.01 * np.sin(t)
    assert np.array_equal(upper_envelope(slow, a, DT), slow)


def test_start_outside_is_reported_and_braked():
    f = DHICBFFilter(1, DT, -0.7, 0.7)
    with pytest.warns(SafetyFilterWarning, match="passed by"):
        f.start_iteration(np.full((101, 1), 0.3), None, position=[0.31], velocity=[0.0])
    assert not f.start_checks[0][0].safe
    u, rec = f.filter(0, [0.7], [0.31], [0.0])
    assert rec.status == "infeasible" and u[0] == -0.7


def test_check_start_reports_when_and_how_much():
    c = check_start(np.full(1001, 0.1), 0.0, 1.0, 1.0, DT)
    assert not c.safe and c.violation == pytest.approx(0.4, abs=1e-3)
    assert c.time == pytest.approx(1.0, abs=2e-3)
    assert check_start(np.full(1001, 0.1), 0.0, 0.1, 1.0, DT).safe


@pytest.mark.parametrize("n", [1, 7])
@pytest.mark.parametrize(
    "bad",
    [True, "0.1", 1 + 2j, None, [np.nan], "shape11", "shape1n", "shapen1"],
)
def test_bad_nominal_is_refused_and_changes_nothing(n, bad):
    f, twin = (DHICBFFilter(n, DT, -0.7, 0.7) for _ in range(2))
    for g in (f, twin):
        g.start_iteration(np.full((11, n), 0.3), None)
        g.filter(0, np.zeros(n), np.zeros(n), np.zeros(n))
    value = (
        {
            "shape11": np.zeros((1, 1)),
            "shape1n": np.zeros((1, n)) if n > 1 else np.zeros((1, 2)),
            "shapen1": np.zeros((n, 1)) if n > 1 else np.zeros((2, 1)),
        }.get(bad, bad)
        if isinstance(bad, str)
        else bad
    )
    if isinstance(value, list) and n > 1:
        value = value * n
    with pytest.raises(InvalidNominalError):
        f.filter(1, value, np.zeros(n), np.zeros(n))
    with pytest.raises(InvalidMeasurementError):
        f.filter(1, np.zeros(n), [True] * n if n > 1 else True, np.zeros(n))
    with pytest.raises(ConfigurationError):
        f.filter(1.0, np.zeros(n), np.zeros(n), np.zeros(n))  # type: ignore[arg-type]
    a, ra = f.filter(1, np.full(n, 0.3), np.full(n, 1e-4), np.zeros(n))
    b, rb = twin.filter(1, np.full(n, 0.3), np.full(n, 1e-4), np.zeros(n))
    assert np.array_equal(a, b) and np.array_equal(ra.gammas, rb.gammas, equal_nan=True)


def test_bad_bounds_and_options():
    f = DHICBFFilter(7, DT, -0.7, 0.7)
    with pytest.raises(ConfigurationError, match="shape"):
        f.start_iteration(np.zeros(11), None)  # (T+1,) for seven joints
    with pytest.raises(ConfigurationError):
        f.start_iteration("0.3", None)
    with pytest.raises(ConfigurationError, match="NaN"):
        f.start_iteration(np.full((11, 7), np.nan), None)
    with pytest.raises(ConfigurationError, match="empty"):
        f.start_iteration(0.1, 0.2)
    one = DHICBFFilter(1, DT, -0.7, 0.7)
    one.start_iteration(np.full(11, 0.3), None)  # (T+1,) is fine for one joint
    with pytest.raises(RuntimeError, match="consecutive"):
        one.filter(3, [0.0], [0.0])
    for kwargs in (
        {"gain_range": (2.0, 1.0)},
        {"braking_fraction": 0.8, "envelope_fraction": 0.5},
        {"velocity": "guess"},
        {"input_delay": -1},
        {"input_delay": True},
        {"confidence": float("nan")},
        {"refit_interval": 3},
        {"identify": "yes"},
    ):
        with pytest.raises(ConfigurationError):
            DHICBFFilter(1, DT, -0.7, 0.7, **kwargs)
    with pytest.raises(ConfigurationError, match="valid"):
        DHICBFFilter(1, DT, -0.7, 0.7, velocity="guess")


def test_wrapper_rebuilds_from_its_spec_and_rejects_unknown_options():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0"), confidence=2.5)
    again = gym.make(env.spec)
    assert isinstance(again, DHICBFSafetyFilter)
    again.reset(seed=0)
    assert again.core.options.confidence == 2.5
    with pytest.raises(ConfigurationError):
        DHICBFSafetyFilter(gym.make("PandaILC-v0"), no_such_option=1)


def test_env_start_outside_the_bound_warns():
    # the env's start check reads the nominal pose; a perturbed start can lie outside
    env = DHICBFSafetyFilter(
        gym.make("PandaILC-v0", upper_bound=1e-4, reference=0.0, initial_state_noise=0.01)
    )
    with pytest.warns(SafetyFilterWarning, match="passed by"):
        for seed in range(10):
            env.reset(seed=seed)


def test_core_imports_without_gymnasium_mujoco_or_proxsuite():
    code = (
        "import sys\n"
        "for m in ('gymnasium', 'mujoco', 'proxsuite'): sys.modules[m] = None\n"
        "import numpy as np\n"
        "from safety_filter import DHICBFFilter\n"
        "f = DHICBFFilter(1, 1e-3, -0.7, 0.7)\n"
        "f.start_iteration(np.full((11, 1), 0.3), None)\n"
        "u, rec = f.filter(0, [0.7], [0.0], [0.0])\n"
        # it computed a correction (|u| <= 0.7 alone is the box clamp, true whatever it did)
        "assert rec.status == 'optimal' and 0.0 < u[0] < 0.69, (u, rec.status)\n"
        "print('ok')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_only_the_oracle_touches_mujoco():
    paths = sorted((ROOT / "safety_filter").glob("*.py"))
    assert ROOT / "safety_filter" / "comparators.py" in paths
    for path in [p for p in paths if p.name != "comparators.py"]:  # the oracle may use MuJoCo
        tree = ast.parse(path.read_text())
        names = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module.split(".")[0])
        assert "mujoco" not in names, path.name


def test_oracle_model_is_the_same_core_on_the_true_state():
    from safety_filter import SafetyFilterWrapper
    from safety_filter.comparators import OracleModel, OracleModelFactory

    env = SafetyFilterWrapper(gym.make("PandaILC-v0", duration=2.0), OracleModelFactory())
    env.reset(seed=0)
    assert isinstance(env.core, DHICBFFilter) and isinstance(env.core.model, OracleModel)
    worst = 0.0
    for _ in range(env.unwrapped.horizon):
        _, _, _, trunc, info = env.step(np.array([0.7]))
        worst = max(worst, info["violation"])
    assert trunc and worst <= 1e-6
    assert env.core.estimate.noise.max() == 0.0


def test_a_custom_joint_model_plugs_in():
    """The rows read only the state a model fills: a known-plant model (the true state and
    gain, written before each step) gives the exact double-integrator filter."""
    from safety_filter.model import JointModel

    class Known:
        n, delay, observes = 1, 0, False

        def __init__(self, plant):
            self.plant = plant
            self.c_max, self.c_min = np.zeros(1), np.zeros(1)
            self.c_max_receding, self.c_min_receding = np.zeros(1), np.zeros(1)

        def bind(self, arrays):
            self.arrays = arrays
            st = arrays.joint
            st.b_low[:], st.b_high[:] = 2.0, 2.0

        def start_iteration(self, record_length):
            pass

        def before_step(self, has_velocity):
            st = self.arrays.joint
            st.q[:], st.v[:] = self.plant.q, self.plant.v
            st.a[:] = 2.0 * self.arrays.sent[:, 0]

        def after_step(self, result):
            return False

        def observe_next(self, ys):
            pass

        def end_iteration(self):
            return False

        def abandon_iteration(self):
            pass

        def summary(self):
            return {}

    plant = JointPlant(np.array([0.5]), damping=0.0, friction=0.0)
    model: JointModel = Known(plant)
    f = DHICBFFilter(1, DT, -0.7, 0.7, model=model)
    r = run_filtered(plant, f, _push(0.7), np.full((2001, 1), 0.1), None, 2000, np.zeros(1))
    assert r["q"][0, :, 0].max() <= 0.1 + 1e-9
    assert f.estimate.capacity[0, 0] == pytest.approx(1.4)


def test_the_envs_known_input_delay_reaches_the_filter():
    env = gym.make("PandaILC-v0", duration=0.1)
    env.unwrapped.input_delay = 2  # as a robot env through libfranka reports it
    wrapped = DHICBFSafetyFilter(env)
    wrapped.reset(seed=0)
    assert wrapped.core.model.delay == 2


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    u_ref=st.floats(-2.0, 2.0),
    rooms=st.lists(st.floats(-50.0, 50.0), min_size=2, max_size=2),
    b_lo=st.floats(0.05, 5.0),
    ratio=st.floats(1.0, 2000.0),
)
def test_balance_rows_is_the_max_min_point(u_ref, rooms, b_lo, ratio):
    """No input on a fine grid has a larger smallest slack (rad/s²) than the one returned; each
    row's slack is its worst case over the gain's two ends, as in the filter's rows."""
    from safety_filter.qp import balance_rows

    gains = (b_lo, b_lo * ratio)
    up, low = rooms

    def smallest(u):
        return min(
            min(up - b * (u - u_ref) for b in gains),
            min(low + b * (u - u_ref) for b in gains),
        )

    u = balance_rows(u_ref, up, low, *gains)
    best = smallest(u)
    grid = u + np.linspace(-1.0, 1.0, 2001) * max(1.0, abs(u - u_ref))
    assert max(smallest(x) for x in grid) <= best + 1e-9 * (1 + abs(best))


def test_delayed_tube_with_a_wide_prior_does_not_chatter_out():
    """A light, fast joint in a ±0.05 rad tube, one step of input delay, 1e-4 rad of noise, no
    velocity sensor, a 1.3 N·m disturbance and a full push, while b is still at its prior
    (0.1…100): the fallback used to alternate between the box ends (±4.5 N·m) and the joint
    passed the bound by 0.18 rad."""
    umax, gap = 4.489, 0.051
    plant = JointPlant(
        np.array([0.549]),
        damping=0.0044,
        friction=0.218,
        delay=1,
        disturbance=lambda t: np.array([1.303 * np.sin(2 * np.pi * 1.32 * t)]),
        sensor=SensorModel(1e-4, 0.0, "none"),
        seed=97,
    )
    f = DHICBFFilter(1, DT, -umax, umax, input_delay=1)
    steps = 2000
    up, lo = np.full((steps + 1, 1), gap), np.full((steps + 1, 1), -gap)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        r = run_filtered(plant, f, _push(umax), up, lo, steps, np.zeros(1), iterations=2)
    q = r["q"][:, :, 0]
    assert q.max() <= gap + 1e-4 + 3e-4 and q.min() >= -gap - 1e-4 - 3e-4, (q.max(), q.min())
    # no bang-bang between the box ends: the input rarely sits at either end
    assert np.mean(np.abs(r["u"]) >= umax - 1e-9) < 0.05


def test_an_estimate_whose_interval_reaches_zero_is_not_used(monkeypatch):
    """b̂ = 0.2 ± 0.3 (κ = 3: the interval reaches below zero) must not replace the prior's
    upper end (a joint 20x lighter than b̂ says would then be pushed at full gain)."""
    import safety_filter.model as model_mod
    from safety_filter.estimation import GainEstimate

    monkeypatch.setattr(
        model_mod,
        "identify_gain",
        lambda *a, **k: GainEstimate(0.2, 0.3, 10, 1e-6, 0.0, 0.0, 0.0, 0.0, -0.5, 0.5),
    )
    plant = JointPlant(np.array([1.0]), sensor=SensorModel(1e-6))
    f = DHICBFFilter(1, DT, -0.7, 0.7, input_delay=0)
    run_filtered(plant, f, _square(0.7, 100), np.full((1001, 1), 0.5), None, 1000, np.zeros(1))
    est = f.estimate
    assert not est.identified[0]
    assert est.b_high[0] == f.options.gain_range[1] and est.b_low[0] == f.options.gain_range[0]
    # the same fit with a tight interval is used
    monkeypatch.setattr(
        model_mod,
        "identify_gain",
        lambda *a, **k: GainEstimate(1.0, 0.02, 10, 1e-6, 0.0, 0.0, 0.0, 0.0, -0.5, 0.5),
    )
    run_filtered(plant, f, _square(0.7, 100), np.full((1001, 1), 0.5), None, 1000, np.zeros(1))
    assert f.estimate.identified[0] and abs(f.estimate.b_high[0] - 1.06) < 1e-9

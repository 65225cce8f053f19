"""The filter when the world changes under it: a plant that changes between iterations, bad
configurations said or refused."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from safety_filter import ConfigurationError, DHICBFFilter, SafetyFilterWarning
from safety_filter.testing import JointPlant, SensorModel, run_filtered

DT = 1e-3
UMAX = 0.7


def _push(k, y, v):
    return np.array([UMAX])


def _alternate(order: str, seed: int, noise: float = 0.0) -> tuple[DHICBFFilter, np.ndarray]:
    """Full torque toward a constant bound on a joint whose inertia alternates between
    iterations (``order``: L light, H three times heavier)."""
    inertia = {"L": 0.63, "H": 1.89}
    plant = JointPlant(
        np.array([0.63]), damping=0.1, friction=0.05, sensor=SensorModel(noise), seed=seed
    )
    core = DHICBFFilter(1, DT, -UMAX, UMAX)

    def before(it: int) -> None:
        plant.inertia = np.array([inertia[order[it]]])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        r = run_filtered(
            plant, core, _push, np.full((3001, 1), 0.2), None, 3000, np.zeros(1), len(order),
            before_iteration=before,
        )  # fmt: skip
    return core, r["q"][:, :, 0]


@pytest.mark.parametrize("order", ["LHLH", "HLHL", "LLHH"])
def test_a_plant_that_changes_between_iterations_is_held_in_the_first_iteration_after(order):
    core, q = _alternate(order, seed=1)
    assert (q - 0.2).max() <= 1e-4, (q - 0.2).max(axis=1)
    heavier = [i for i in range(1, len(order)) if order[i] == "H" and order[i - 1] == "L"]
    # each light-to-heavy switch is seen as a change (the model cannot explain the motion)
    seen = {it for it, _, _ in core.model.changes}
    assert set(heavier) <= seen, (heavier, core.model.changes)
    # and the model follows the plant: at the end it holds the last iteration's gain
    b = 1.0 / (0.63 if order[-1] == "L" else 1.89)
    est = core.estimate
    assert est.identified[0] and est.b_low[0] <= b <= est.b_high[0]


def test_an_unchanging_plant_is_never_taken_for_a_changed_one():
    """The change monitor's band covers what the identified model's own data show: noise,
    friction in both directions of motion, the filter's own braking."""
    plant = JointPlant(
        np.array([0.63]), damping=0.1, friction=0.05, sensor=SensorModel(2e-5), seed=3
    )
    core = DHICBFFilter(1, DT, -UMAX, UMAX)
    rng = np.random.default_rng(0)
    levels = rng.uniform(-UMAX, UMAX, 40)

    def square(k, y, v):
        return np.array([levels[(k // 150) % levels.size]])

    t = np.arange(3001) * DT
    upper = (0.3 + 0.05 * np.sin(2 * np.pi * 0.5 * t))[:, None]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        r = run_filtered(plant, core, square, upper, -upper, 3000, np.zeros(1), 5)
    assert core.estimate.identified[0]
    assert core.model.changes == []
    assert (r["q"][:, :, 0] - upper[:, 0]).max() <= 1e-4 + 6e-5


def test_a_box_that_cannot_brake_is_said_and_its_start_is_unsafe():
    core = DHICBFFilter(1, DT, 0.1, 0.7)
    with pytest.warns(SafetyFilterWarning, match="leaves no deceleration toward the upper"):
        core.start_iteration(np.full((1001, 1), 0.2), None, position=np.zeros(1))
    assert not core.start_checks[0][0].safe


def test_a_deceleration_floor_above_the_capacity_is_said():
    core = DHICBFFilter(1, DT, -UMAX, UMAX, deceleration_floor=5.0)
    with pytest.warns(SafetyFilterWarning, match="deceleration_floor=5 rad/s² is above"):
        core.start_iteration(np.full((1001, 1), 0.2), None, position=np.zeros(1))


def test_a_bound_shorter_than_the_iteration_is_refused_or_said():
    core = DHICBFFilter(1, DT, -UMAX, UMAX)
    with pytest.raises(ConfigurationError, match="give the bound at every sample"):
        core.start_iteration(np.full((501, 1), 0.2), None, horizon=1000)
    core.start_iteration(np.full((11, 1), 0.2), None, position=np.zeros(1))
    with pytest.warns(SafetyFilterWarning, match="their last sample is held"):
        for k in range(20):
            core.filter(k, np.zeros(1), np.zeros(1), np.zeros(1))


def test_a_first_measurement_outside_is_said_without_a_start_state():
    core = DHICBFFilter(1, DT, -UMAX, UMAX)
    core.start_iteration(np.full((1001, 1), 0.2), None)
    with pytest.warns(SafetyFilterWarning, match="no safe path under the upper bound"):
        core.filter(0, np.zeros(1), np.array([0.6]), np.zeros(1))
    assert not core.start_checks[0][0].safe


@pytest.mark.parametrize(
    ("option", "words"),
    [
        ({"confidence": 1e-9}, "less than one standard deviation"),
        ({"gain_range": (1e-9, 1e9)}, "brakes almost at once"),
        ({"noise_prior": 1.0}, "the first margins are that wide"),
    ],
)
def test_implausible_options_are_said(option, words):
    with pytest.warns(SafetyFilterWarning, match=words):
        DHICBFFilter(1, DT, -UMAX, UMAX, **option)


@pytest.mark.parametrize(
    ("option", "words"),
    [
        ({"sensing_delay": -1}, 'sensing_delay must be "unknown" or an integer'),
        ({"sensing_delay": "late"}, 'sensing_delay must be "unknown" or an integer'),
        ({"max_hold": 0}, "max_hold must be an integer in 1…200"),
        ({"change_steps": -3}, "change_steps must be an integer in 0…10000"),
    ],
)
def test_the_time_and_change_options_are_validated(option, words):
    with pytest.raises(ConfigurationError, match=words):
        DHICBFFilter(1, DT, -UMAX, UMAX, **option)


def test_elapsed_is_validated():
    core = DHICBFFilter(1, DT, -UMAX, UMAX)
    core.start_iteration(0.2, None, position=np.zeros(1))
    with pytest.raises(ConfigurationError, match="first step of an iteration has elapsed=1"):
        core.filter(0, np.zeros(1), np.zeros(1), elapsed=3)
    core.filter(0, np.zeros(1), np.zeros(1))
    with pytest.raises(ConfigurationError, match="elapsed must be an integer >= 1"):
        core.filter(1, np.zeros(1), np.zeros(1), elapsed=0)


# ------------------------------------------------------------------ classes held since issue 21
def _ride(plant, core, upper, lower, steps, iterations, before=None, nominal=None):
    """Full torque toward the upper bound (or ``nominal``) for ``iterations`` iterations; the
    true position (iterations, steps+1)."""
    box = float(core.u_max[0])
    push = nominal or (lambda k, y, v: np.array([box]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        r = run_filtered(
            plant, core, push, upper, lower, steps, np.zeros(1), iterations,
            before_iteration=before,
        )  # fmt: skip
    return r["q"][:, :, 0]


@pytest.mark.parametrize("seed", [1, 8, 14])
def test_two_bounds_closing_in_are_held_together(seed):
    """A tube c ± w(t) whose half-width w narrows and widens again: riding the falling upper
    bound drives the joint toward the rising lower one, whose row, extrapolating that bound in
    a straight line, asked for braking the upper one forbade (their max-min split the
    shortfall: on the plant of issue 21, 146, 105 and 116 samples past 1e-4 rad in three
    iterations; on these draws 223, 463 and 280 in the worst iteration, up to 3.1 mm). The
    rows now credit the bounds' known future (the lower one stops rising)."""
    rng = np.random.default_rng(seed)
    inertia = rng.uniform(0.5, 3.0)
    accel = rng.uniform(1.2, 3.0)  # rad/s² of the box
    half = rng.uniform(0.07, 0.12)
    amp = rng.uniform(0.7, 0.85) * half
    # the half-width's own acceleration stays below 0.45 of the box's: following the centre
    # (at rest) is a safe path with room to spare
    freq = min(rng.uniform(0.4, 0.8), np.sqrt(0.45 * accel / amp) / (2 * np.pi))
    steps = 3000
    t = np.arange(steps + 1) * DT
    w = (half + amp * np.sin(2 * np.pi * freq * t + rng.uniform(0, 0.5)))[:, None]
    plant = JointPlant(
        np.array([inertia]), damping=0.02 * inertia, sensor=SensorModel(0.0), seed=seed
    )
    core = DHICBFFilter(1, DT, -inertia * accel, inertia * accel)
    q = _ride(plant, core, w, -w, steps, 3)
    past = np.maximum(q - w[:, 0], -w[:, 0] - q)
    assert (past <= 1e-4).all(), ((past > 1e-4).sum(axis=1), past.max(axis=1))


def test_friction_that_lets_go_inside_an_iteration_is_seen_in_the_measured_velocity():
    """A joint pushed toward a constant bound against dry friction of 0.6 of its box, identified
    in the first iteration; in the second the friction drops to 0.08 of the box while the joint
    creeps near the bound. The observer, slowed once the gain was identified, lags the jump of
    the acceleration; the measured velocity does not."""
    inertia, umax = 2.3, 2.3 * 7.0
    plant = JointPlant(
        np.array([inertia]), damping=0.2, friction=0.6 * umax,
        sensor=SensorModel(0.0, 1e-6, "measured"), seed=4,
    )  # fmt: skip
    core = DHICBFFilter(1, DT, -umax, umax)

    def before(it: int) -> None:
        plant.set(friction=0.6 * umax)
        if it == 1:
            plant.change_at(0.9, friction=0.08 * umax)

    q = _ride(plant, core, np.full((2001, 1), 0.18), None, 2000, 2, before)
    assert core.estimate.identified[0]
    assert (q - 0.18).max() <= 1e-4 + 1e-6, (q - 0.18).max(axis=1)

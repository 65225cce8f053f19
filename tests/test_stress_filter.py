"""The plant and timing zoo does what its docstrings say, and the stress harness runs.

The zoo: held commands hold, a delayed sensor lags by its delay, a freeze repeats the reading,
a change at time t changes the dynamics from t on, the coupled plant's energy changes by the
work done on it and its Coriolis torques are those of its M(q), the witness finds a safe path
where one exists. The harness (``scripts.stress_filter``): its quick run writes its files, a
replayed case is the same case, and the default filter holds the plain rigid class (the only
class it is required to hold today; the others are what it is measured against).
"""

from __future__ import annotations

import itertools
import json
import math
from typing import Any, NamedTuple

import numpy as np
import pytest

from safety_filter.errors import ConfigurationError
from safety_filter.testing import (
    CommandHolds,
    CoupledPlant,
    DrivenJoints,
    GravityLoad,
    GravityTerm,
    JointPlant,
    Pull,
    SensorFreezes,
    SensorModel,
    falling_bound,
    narrowing_tube,
    oracle_run,
    random_inertia_matrix,
    run_filtered,
)


class _Record(NamedTuple):
    fallback: bool
    status: str


class _Echo:
    """A stand-in filter that forwards the nominal and records the steps it was called at."""

    def __init__(self) -> None:
        self.calls: list[int] = []
        self.elapsed: list[int] = []

    def start_iteration(
        self, upper: Any, lower: Any, position: Any = None, velocity: Any = None
    ) -> None:
        self.calls, self.elapsed = [], []

    def filter(self, k: int, xi: Any, y: Any, v: Any, *, elapsed: int = 1) -> tuple[Any, _Record]:
        self.calls.append(k)
        self.elapsed.append(elapsed)
        return np.asarray(xi, dtype=float), _Record(False, "optimal")

    def end_iteration(self) -> None:
        pass


def _holding_plant(reading: str = "dropped", **kw: Any) -> JointPlant:
    holds = CommandHolds(rate=kw.pop("rate", 60.0), reading=reading, seed=3, **kw)  # type: ignore[arg-type]
    return JointPlant(np.array([1.0]), holds=holds)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each run of True."""
    edges = np.diff(np.r_[0, mask.astype(int), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


# ---------------------------------------------------------------------------------- holds
def test_a_held_command_keeps_the_previous_input_for_its_length() -> None:
    plant = _holding_plant(steps=(3, 7), burst=(1, 3), gap=2)
    plant.reset(np.zeros(1))
    applied, held = [], []
    for k in range(3000):
        plant.step(np.array([k + 1.0]))  # every fresh input differs from the last
        applied.append(plant.applied[0])
        held.append(plant.held)
    applied_a, held_a = np.array(applied), np.array(held)
    runs = _runs(held_a)[:-1]  # the last may be cut by the end of the run
    assert len(runs) > 20
    for start, end in runs:
        assert start > 0
        assert np.all(applied_a[start:end] == applied_a[start - 1])  # the previous input
        # a hold is 3-7 steps; two holds of a burst may touch only through a fresh gap
        assert 3 <= end - start <= 7
    fresh = ~held_a
    assert np.all(applied_a[fresh] == np.flatnonzero(fresh) + 1.0)
    gaps = [b[0] - a[1] for a, b in itertools.pairwise(runs)]
    assert min(gaps) == 2  # bursts: the next hold after exactly `gap` fresh inputs


def test_holds_start_only_on_outputs_at_the_threshold() -> None:
    plant = _holding_plant(steps=(2, 2), threshold=0.9)
    plant.reset(np.zeros(1))
    held_after = []
    for k in range(4000):
        u = 1.0 if (k // 50) % 2 == 0 else 0.5
        prev = float(plant.applied[0])
        was_holding = plant.hold_left > 0
        plant.step(np.array([u]))
        if plant.held and not was_holding:
            held_after.append(prev)
    assert held_after and min(held_after) >= 0.9


@pytest.mark.parametrize("reading", ["dropped", "late"])
def test_run_filtered_calls_the_filter_as_the_hold_reading_says(reading: str) -> None:
    plant = _holding_plant(reading, steps=(5, 5), rate=20.0)
    core = _Echo()
    r = run_filtered(
        plant, core, lambda k, y, v: np.array([k + 1.0]), None, None, 1500, np.zeros(1)
    )
    held, applied, nominal = r["held"][0], r["applied"][0, :, 0], r["nominal"][0, :, 0]
    runs = _runs(held)
    assert runs
    assert core.calls == list(range(len(core.calls)))
    if reading == "dropped":
        assert int(r["calls"][0]) == 1500 and set(core.elapsed) == {1}
        for _start, end in runs[:-1]:  # the input after a hold is fresh: that of its own step
            assert applied[end] == nominal[end] == end + 1.0
    else:
        # no call during a hold: the input computed before it acts when it ends
        assert int(r["calls"][0]) == 1500 - held.sum()
        # each call after a late cycle is told the periods it took: the hold and the late input
        assert sorted(set(core.elapsed)) == [1, 6]
        assert core.elapsed.count(6) in (len(runs) - 1, len(runs))  # the last may end the run
        for start, end in runs[:-1]:
            assert np.all(nominal[start : end + 1] == nominal[start])
            assert applied[end] == nominal[start]


# ---------------------------------------------------------------------------------- sensing
@pytest.mark.parametrize("delay", [1, 4, 10])
def test_a_delayed_sensor_lags_by_its_delay(delay: int) -> None:
    plant = JointPlant(np.array([0.5]), sensor=SensorModel(delay=delay))
    plant.reset(np.array([0.1]))
    true_q, true_v, seen_q, seen_v = [], [], [], []
    for k in range(300):
        y, v = plant.measure()
        seen_q.append(y[0])
        seen_v.append(v[0])  # type: ignore[index]
        true_q.append(plant.q[0])
        true_v.append(plant.v[0])
        plant.step(np.array([math.sin(0.05 * k)]))
    assert np.array_equal(seen_q[delay:], true_q[:-delay])
    assert np.array_equal(seen_v[delay:], true_v[:-delay])
    assert np.all(np.array(seen_q[:delay]) == 0.1)  # at rest at the start before it


def test_a_freeze_repeats_the_reading_for_its_length_and_starts_on_approach() -> None:
    fz = SensorFreezes(rate=0.0, steps=(20, 40), approach=0.05, seed=1)
    plant = JointPlant(np.array([1.0]), sensor=SensorModel(1e-5, velocity="difference", freezes=fz))
    plant.reset(np.zeros(1))
    ys, frozen, qs = [], [], []
    for _ in range(800):
        y, _v = plant.measure()
        ys.append(y[0])
        frozen.append(plant.frozen)
        qs.append(plant.q[0])
        plant.step(np.array([0.2]))
    runs = _runs(np.array(frozen))
    assert len(runs) == 1  # once per iteration, on the approach only (rate 0)
    start, end = runs[0]
    assert 20 <= end - start <= 40
    assert qs[start] >= 0.05 > qs[start - 1]
    assert np.all(np.array(ys[start:end]) == ys[start - 1])  # the last fresh reading again
    assert ys[end] != ys[start - 1]


def test_the_differenced_velocity_after_a_freeze_spans_the_freeze() -> None:
    fz = SensorFreezes(rate=0.0, steps=(30, 30), approach=0.01, seed=0)
    plant = JointPlant(np.array([1.0]), sensor=SensorModel(velocity="difference", freezes=fz))
    plant.reset(np.zeros(1), np.array([0.5]))
    vs = []
    for _ in range(100):
        _y, v = plant.measure()
        vs.append(v[0])  # type: ignore[index]
        plant.step(np.zeros(1))
    assert max(vs) == pytest.approx(0.5, rel=1e-9)  # no spike of 30x the speed


# ---------------------------------------------------------------------------------- changes
def test_a_change_at_time_t_changes_the_dynamics_from_t_on() -> None:
    plant = JointPlant(np.array([2.0]), loads=(Pull(0.0),))
    plant.change_at(0.010, gain=3.0)
    plant.change_at(0.020, inertia=1.0, loads=(Pull(0.5),))
    plant.reset(np.zeros(1))
    acc = []
    for _ in range(30):
        v = plant.v[0]
        plant.step(np.ones(1))
        acc.append((plant.v[0] - v) / plant.dt)
    assert acc[:10] == pytest.approx([0.5] * 10)  # the steps from t = 0 to 0.009
    assert acc[10:20] == pytest.approx([1.5] * 10)  # from t = 0.010 on
    assert acc[20:] == pytest.approx([3.5] * 10)
    assert plant.pending_changes == []


def test_a_pending_change_survives_a_reset_and_happens_once() -> None:
    plant = JointPlant(np.array([1.0]))
    plant.change_at(0.5, gain=0.5)
    plant.reset(np.zeros(1))  # run_filtered resets after before_iteration queued the change
    assert len(plant.pending_changes) == 1
    for _ in range(600):
        plant.step(np.ones(1))
    assert np.asarray(plant.gain)[0] == 0.5 and plant.pending_changes == []


def test_set_refuses_parameters_it_cannot_change() -> None:
    plant = JointPlant(np.array([1.0]))
    with pytest.raises(ConfigurationError, match="changeable"):
        plant.set(mass=3.0)
    with pytest.raises(ConfigurationError, match="changeable"):
        plant.change_at(0.1, delay=2)


def test_a_change_between_iterations_acts_from_the_next_iteration() -> None:
    plant = JointPlant(np.array([1.0]))
    scales = [1.0, 3.0, 1.0]
    r = run_filtered(
        plant, _Echo(), lambda k, y, v: np.array([0.3]), None, None, 100, np.zeros(1), 3,
        before_iteration=lambda i: plant.set(inertia=scales[i]),
    )  # fmt: skip
    acc = np.diff(r["v"][:, :, 0], axis=1) / plant.dt
    for i, s in enumerate(scales):
        assert acc[i] == pytest.approx(np.full(100, 0.3 / s))


def test_loads_pull_the_way_their_docstrings_say() -> None:
    q, v = np.array([0.0, 0.3]), np.zeros(2)
    assert GravityLoad(2.0)(0.0, q, v) == pytest.approx([2.0, 2.0 * math.cos(0.3)])
    assert GravityLoad(2.0, angle=0.0)(0.0, np.zeros(1), v[:1]) == pytest.approx([0.0])
    p = Pull(0.4, 0.1, 2.0)
    assert p(0.125, q, v) == pytest.approx(0.5)  # sin(2π·2·0.125) = 1
    plant = JointPlant(np.array([1.0]), loads=(Pull(0.45),), friction=0.0)
    plant.reset(np.zeros(1))
    plant.step(np.array([-0.45]))  # the box just holds it
    assert plant.v[0] == pytest.approx(0.0, abs=1e-15)


# ---------------------------------------------------------------------------------- coupled
def _coupled(rng: np.random.Generator, **kw: Any) -> CoupledPlant:
    m0 = random_inertia_matrix(rng, [1.2, 0.6, 0.3], 0.8)
    lam = float(np.linalg.eigvalsh(m0).min())
    var = np.zeros((3, 3, 3))
    for k in (1, 2):
        a = rng.normal(size=(3, 3))
        s = a + a.T
        var[k] = s / np.abs(np.linalg.eigvalsh(s)).max() * 0.4 * lam
    gravity = (GravityTerm(3.0, (0,)), GravityTerm(1.5, (0, 1), -1.2), GravityTerm(0.5, (0, 1, 2)))
    return CoupledPlant(m0, var, gravity=gravity, compensation=0.6, **kw)


def test_the_coupled_plants_energy_changes_by_the_work_done_on_it() -> None:
    rng = np.random.default_rng(4)
    plant = _coupled(
        rng, damping=0.05, friction=0.03, loads=(Pull([0.1, -0.2, 0.0], 0.1, 1.0),), dt=1e-4
    )
    plant.reset(np.array([0.2, -0.4, 0.6]), np.array([0.5, -1.0, 2.0]))
    e0, work, dissipated = plant.energy(), 0.0, 0.0
    for k in range(20000):
        u = np.array([math.sin(3e-4 * k), 0.4 * math.cos(7e-4 * k), -0.2])
        p0 = plant.power(u)
        plant.step(u)
        w = 0.5 * (p0 + plant.power(u)) * plant.dt
        work += w
        dissipated += abs(w)
    assert plant.energy() - e0 == pytest.approx(work, abs=2e-3 * dissipated)
    assert abs(plant.energy() - e0) > 0.05  # the check is not of a plant at rest


def test_the_coupled_plant_alone_keeps_its_energy() -> None:
    plant = _coupled(np.random.default_rng(5), dt=1e-4)
    plant.reset(np.array([0.3, 0.2, -0.1]), np.array([1.0, -2.0, 1.5]))
    e0 = plant.energy()
    for _ in range(10000):
        plant.step(np.zeros(3))
    assert plant.energy() == pytest.approx(e0, rel=2e-3)
    assert np.abs(plant.q - [0.3, 0.2, -0.1]).max() > 0.1  # it moved


def test_the_coriolis_torque_is_that_of_the_inertia_matrix() -> None:
    """C(q, q̇)q̇ = Ṁ q̇ − ½ ∂(q̇ᵀ M q̇)/∂q, by central differences of M(q)."""
    plant = _coupled(np.random.default_rng(6))
    rng = np.random.default_rng(7)
    for _ in range(5):
        q, v = rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3)
        h = 1e-6
        mdot = (plant.mass(q + h * v) - plant.mass(q - h * v)) / (2 * h)
        grad = np.array(
            [
                (v @ plant.mass(q + h * e) @ v - v @ plant.mass(q - h * e) @ v) / (2 * h)
                for e in np.eye(3)
            ]
        )
        assert plant.coriolis(q, v) == pytest.approx(mdot @ v - 0.5 * grad, abs=1e-6)


def test_gravity_is_compensated_by_the_given_share() -> None:
    g = (GravityTerm(2.0, (0,)), GravityTerm(1.0, (0, 1), 0.3))
    q = np.array([0.2, -0.5])
    full = CoupledPlant(np.eye(2), gravity=g).gravity_torque(q)
    assert full == pytest.approx(
        [-2 * math.sin(0.2 - math.pi / 2) - math.sin(-0.3 + 0.3), -math.sin(0.0)]
    )
    part = CoupledPlant(np.eye(2), gravity=g, compensation=0.75)
    assert part.other_torque(0.0, q, np.zeros(2)) == pytest.approx(0.25 * full)


def test_a_coupled_plant_that_is_not_positive_definite_is_refused() -> None:
    var = np.zeros((2, 2, 2))
    var[1] = np.eye(2)
    with pytest.raises(ConfigurationError, match="positive definite"):
        CoupledPlant(np.eye(2), var)
    with pytest.raises(ConfigurationError, match="symmetric"):
        CoupledPlant(np.array([[1.0, 0.2], [0.0, 1.0]]))


def test_random_inertia_matrices_have_the_diagonal_and_coupling_asked_for() -> None:
    rng = np.random.default_rng(0)
    corr = []
    for _ in range(50):
        m = random_inertia_matrix(rng, [2.0, 0.5, 0.1], 0.9)
        assert np.allclose(m, m.T) and np.linalg.eigvalsh(m).min() > 0
        assert np.diag(m) == pytest.approx([2.0, 0.5, 0.1])
        c = m / np.sqrt(np.outer(np.diag(m), np.diag(m)))
        corr.append(np.abs(c[np.triu_indices(3, 1)]).max())
    assert max(corr) <= 0.9 and max(corr) > 0.6


def test_the_panda_anchor_is_the_models_coupled_inertia() -> None:
    from scripts.stress_filter import panda_inertia

    m = panda_inertia()
    assert m.shape == (2, 2) and np.allclose(m, m.T) and np.linalg.eigvalsh(m).min() > 0
    minv = np.linalg.inv(m)
    assert abs(minv[0, 1]) > minv[0, 0]  # joint 4's torque moves joint 2 more than its own


# ---------------------------------------------------------------------------------- bounds, witness
def test_a_narrowing_tube_keeps_its_gap_and_refuses_to_close() -> None:
    up, lo = narrowing_tube(2000, 1e-3, 0.1, 0.1, 0.08, 1.0, 0.02, 0.3)
    assert (up - lo).min() >= 2 * (0.1 - 0.08) - 1e-12
    assert (up - lo).min() < 2 * (0.1 - 0.08) + 1e-3
    with pytest.raises(ConfigurationError):
        narrowing_tube(10, 1e-3, 0.0, 0.1, 0.1, 1.0)


def test_a_falling_bound_steps_or_ramps_at_its_time() -> None:
    step = falling_bound(1000, 1e-3, 0.2, 0.25, at=0.3)
    assert step[299] == 0.2 and step[300] == pytest.approx(-0.05)
    ramp = falling_bound(1000, 1e-3, 0.2, 0.2, at=0.1, duration=0.2)
    assert ramp[100] == 0.2 and ramp[200] == pytest.approx(0.1) and ramp[300] == pytest.approx(0.0)


@pytest.mark.parametrize(("pull", "safe"), [(0.45, True), (0.8, False)])
def test_the_witness_finds_a_safe_path_exactly_when_the_box_can_hold_the_pull(
    pull: float, safe: bool
) -> None:
    plant = JointPlant(np.array([0.63]), damping=0.1, friction=0.05, loads=(Pull(pull),))
    box = (np.array([-0.7]), np.array([0.7]))
    r = oracle_run(plant, np.full((2001, 1), 0.1), None, 2000, np.zeros(1), box, np.array([0.3]))
    assert (r["q"].max() <= 0.1) == safe
    assert np.abs(r["u"]).max() <= 0.7


def test_the_witness_holds_a_joint_against_a_driven_neighbour() -> None:
    m = np.array([[1.0, -0.6], [-0.6, 1.0]])
    plant = CoupledPlant(m, damping=0.1)

    def spin(k: int, y: Any, v: Any) -> Any:
        return np.array([2.0 * np.sign(math.sin(2 * math.pi * 2.0 * k * 1e-3) + 1e-12)])

    driven = DrivenJoints((0,), spin)
    bound = np.full((2001, 1), 0.05)
    box = (np.array([-2.0]), np.array([2.0]))
    r = oracle_run(plant, bound, -bound, 2000, np.zeros(2), box, np.array([0.5]), driven=driven)
    assert np.abs(r["q"][:, 0]).max() <= 0.05
    assert np.abs(r["q"][:, 1]).max() > 0.1  # the neighbour did move


# ---------------------------------------------------------------------------------- harness
def test_the_quick_harness_runs_and_writes_its_files(tmp_path: Any) -> None:
    from scripts import stress_filter

    assert stress_filter.main(["--quick", "--jobs", "1", "--out", str(tmp_path)]) == 0
    meta = json.loads((tmp_path / "stress.json").read_text())
    from scripts.provenance import SCHEMA

    assert meta["schema"] == SCHEMA and meta["name"] == "stress"
    for key in ("command", "commit", "clean_tree", "machine", "versions"):
        assert key in meta["provenance"]
    if meta["provenance"]["commit"] != "unknown":
        assert meta["seeds"]["held-out"] == int(meta["provenance"]["commit"][:8], 16)
    assert set(meta["summary"]) == set(meta["tables"]) == {"development", "held_out"}
    assert set(meta["by_class"]["development"]) == set(stress_filter.CLASSES)
    dev = meta["by_class"]["development"]
    assert meta["summary"]["development"]["failing_with_safe_path"] == sum(
        c["failing_with_safe_path"] for c in dev.values()
    )
    assert len(meta["cases"]) == 2 * len(stress_filter.CLASSES)
    assert {c["nominal"] for c in meta["cases"]} == set(stress_filter.NOMINALS)
    md = (tmp_path / "stress.md").read_text()
    assert "held-out seed" in md and "| rigid |" in md
    # a replayed case is the same case
    row = meta["cases"][5]
    again = stress_filter.run_case(
        stress_filter.draw_case(row["seed"], row["class"], row["case"], 1000)
    )
    assert again["max_violation"] == row["max_violation"] and again["viol"] == row["viol"]


def test_an_unknown_class_is_refused_with_the_list() -> None:
    from scripts import stress_filter

    with pytest.raises(KeyError, match="classes: rigid"):
        stress_filter.draw_case(1, "rigid_body", 0)
    with pytest.raises(SystemExit):
        stress_filter.main(["--classes", "rigid_body"])


def test_the_default_filter_holds_the_plain_rigid_class() -> None:
    """No regression on what holds today: the base draw (noise, encoder, velocity source,
    damping, friction, constant and sine bounds) under every nominal."""
    from scripts.stress_filter import draw_case, run_case

    rows = [run_case(draw_case(7, "rigid", i, 1500)) for i in range(5)]
    assert {r["nominal"] for r in rows} == {"push", "square", "pd", "bang", "ilc"}
    assert all(r["safe_path"] for r in rows)
    assert [r["viol"] for r in rows] == [0] * 5, [(r["case"], r["max_violation"]) for r in rows]

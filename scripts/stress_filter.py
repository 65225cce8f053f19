"""Stress the default safety filter where the world changes under it: plants that change between
or inside iterations, stale or frozen measurements, held commands, coupled joints, bounds that
close in or leave no safe path.

Each *class* (``CLASSES``) is a family of plants drawn at random (``safety_filter.testing``:
:class:`~safety_filter.testing.JointPlant`, :class:`~safety_filter.testing.CoupledPlant`); a
*case* is one draw, from its own generator ``(seed, class, case)`` (``--replay`` reruns one),
with one nominal in turn (``NOMINALS``) over 2-5 iterations of 2 s at 1 kHz. Every class
starts from the same base draw: inertia 0.1-5 kg·m², a torque box giving 0.5-10 rad/s²,
damping, dry friction up to 0.15 of the box, position noise up to 5e-5 rad, encoder steps up to
1e-5 rad, a measured, differenced or absent velocity, a constant (0.05-0.3 rad) or sinusoidal
upper bound; then the class changes one thing (see ``CLASSES``).

Measured on the TRUE position: samples past the bound by more than 1e-4 rad + 3σ of the noise +
the encoder step ("viol"), the largest violation (rad), infeasible steps, the RMSE to the
reference clipped into the bounds (``pd`` and ``ilc``; the price of conservatism) and the mean
gap to the upper bound (``push``). For every case a privileged witness
(:func:`safety_filter.testing.oracle_run`: the true state and model, the same box, holds and
changes) says whether a safe path exists; for changes inside an iteration, also whether one
exists from the true state at the first step the filter could have seen the change
("recoverable"); for bounds without a safe path, the samples outside against the witness's
("recovery ratio": samples outside over the fewest the box allows, per iteration).

Two seeds are run: a development seed (``--seed``) and a held-out seed derived from the code's
commit (``int(commit[:8], 16)``, or ``--held-out-seed``), reported side by side.

Usage::

    python -m scripts.stress_filter --jobs 2 --out docs/benchmarks/stress     # ~15 min, 2 cores
    python -m scripts.stress_filter --quick --out /tmp/stress                   # < 1 min
    python -m scripts.stress_filter --replay 1 between_inertia 3               # one case again

Writes ``stress.json``, a result file of the project's schema (``scripts.provenance``:
``write_result``; its summary the totals per seed, :func:`headline`; its tables the summary per
class and seed; ``by_class`` and every case beside them) and ``stress.md`` (the tables) to
``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from safety_filter import DHICBFFilter
from safety_filter.testing import (
    CommandHolds,
    CoupledPlant,
    DrivenJoints,
    GravityLoad,
    GravityTerm,
    JointPlant,
    PlantBase,
    Pull,
    SensorFreezes,
    SensorModel,
    falling_bound,
    narrowing_tube,
    oracle_run,
    random_inertia_matrix,
    run_filtered,
)

__all__ = [
    "CHANGE_KINDS",
    "CLASSES",
    "NOMINALS",
    "Case",
    "draw_case",
    "headline",
    "held_out_seed",
    "main",
    "panda_inertia",
    "run_case",
    "summarise",
]

Array = NDArray[np.float64]
DT = 1e-3
NOMINALS = ("push", "square", "pd", "bang", "ilc")
"""``push``: the box toward the upper bound; ``square``: ±box at 5 Hz; ``pd``: a PD (15 rad/s
on the nominal inertia) on a reference 50 % beyond the bound; ``bang``: ±box switching at random
(mean 100 ms); ``ilc``: a P-type ILC feedforward on top of a PD, learning a reference 50 %
beyond the bound over the iterations. A case's nominal is ``NOMINALS[case % 5]``."""

CHANGE_KINDS = ("gain", "inertia", "payload", "pull", "gravity", "friction")
"""What changes in the ``between_*`` and ``inside_*`` classes: the actuator gain (weaker by
0.3-0.7), the inertia (×1.5-4), a payload (inertia +30-200 % and an uncompensated gravity load
of 0.1-0.6 of the box), a pull toward the bound (0.1-0.7 of the box, slowly varying by up to
0.2), a gravity-like load ``−w sin(q + θ)`` (w 0.1-0.7 of the box), the dry friction (0-0.1 →
0.3-0.8 of the box)."""

ORDERS = ("up", "down", "alternating")
"""Between iterations: ``up`` the nominal plant first, the changed one from a random iteration
on; ``down`` the reverse; ``alternating`` nominal, changed, nominal, …"""


def held_out_seed(commit: str) -> int:
    """The held-out seed of a commit: its first 8 hex digits as an integer."""
    return int(commit[:8], 16)


def panda_inertia(
    pose: tuple[float, ...] = (0.0, 1.2, 0.0, -0.3, 0.0, 1.57, 0.785),
    joints: tuple[int, ...] = (2, 4),
) -> Array:
    """The shipped Panda model's joint-space inertia (kg·m², armature included, ``mj_fullM``)
    at ``pose`` (rad, 7 joints), restricted to ``joints`` (1-based). The default, the stretched
    pose and joints 2 and 4, couples them strongly: correlation −0.86, and joint 4's torque moves
    joint 2 more than joint 2's own (M⁻¹ 1.73 against 1.08)."""
    import mujoco

    from panda_ilc_env.env import MODEL_PATH

    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    d.qpos[: len(pose)] = pose
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    idx = np.asarray(joints) - 1
    return full[np.ix_(idx, idx)].copy()


@dataclass
class Case:
    """One drawn case: how to build its plant, what changes when, the bounds and the box."""

    cls: str
    seed: int
    index: int
    nominal: str
    make_plant: Callable[[], PlantBase]
    upper: Array
    lower: Array | None
    umax: Array
    inertia: Array
    """What the nominals assume (kg·m², per filtered joint): the base plant's."""
    capacity: Array
    """Net deceleration (rad/s², per filtered joint) the witness plans its envelope with."""
    steps: int = 2000
    iterations: int = 3
    q0: Array | None = None
    schedule: Callable[[PlantBase, int], None] | None = None
    driven: DrivenJoints | None = None
    options: dict[str, Any] = field(default_factory=dict)
    tolerance: float = 1e-4
    change: dict[str, int] | None = None
    """The first iteration (and step, inside one) that runs the changed plant."""
    pull_exceeds_box: bool = False
    params: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------- draws
def _r(x: Any) -> Any:
    """Rounded for the JSON."""
    if isinstance(x, np.ndarray):
        return [_r(v) for v in x.tolist()]
    if isinstance(x, list | tuple):
        return [_r(v) for v in x]
    if isinstance(x, float):
        return float(f"{x:.4g}") if math.isfinite(x) else None
    return x


def _g(x: float | None) -> str:
    """A number for the markdown table, "–" for none."""
    return "–" if x is None else f"{x:.2g}"


def _base(rng: np.random.Generator, n: int, steps: int) -> dict[str, Any]:
    """The draw every class starts from (module docstring)."""
    inertia = 10 ** rng.uniform(-1.0, math.log10(5.0), n)
    accel = 10 ** rng.uniform(math.log10(0.5), 1.0, n)
    umax = inertia * accel
    noise = float(rng.choice([0.0, 1e-6, 1e-5, 5e-5]))
    resolution = float(rng.choice([0.0, 0.0, 1e-6, 1e-5]))
    velocity = str(rng.choice(["measured", "difference", "none"]))
    t = np.arange(steps + 1) * DT
    level = rng.uniform(0.05, 0.3, n)
    if rng.random() < 0.7:
        upper, lower, bound = np.tile(level, (steps + 1, 1)), None, "constant"
    else:  # a sine the joint can follow with a third of its box
        freq = rng.uniform(0.2, 1.0)
        amp = np.minimum(0.5 * level, 0.3 * accel / (2 * math.pi * freq) ** 2)
        upper = level + amp * np.sin(2 * math.pi * freq * t)[:, None]
        lower, bound = np.full((steps + 1, n), -0.1), "sine"
    return {
        "inertia": inertia,
        "umax": umax,
        "damping": inertia * 10 ** rng.uniform(-2.0, 0.0, n),
        "friction": rng.uniform(0.0, 0.15, n) * umax,
        "sensor": SensorModel(noise, resolution, velocity, 10.0 * noise),  # type: ignore[arg-type]
        "upper": upper,
        "lower": lower,
        "bound": bound,
        "level": level,
    }


def _joint_case(
    cls: str, seed: int, index: int, rng: np.random.Generator, b: dict[str, Any], **extra: Any
) -> Case:
    """A case on a one-joint JointPlant from the base draw ``b``; ``extra`` sets Case fields
    and, under ``plant``, JointPlant keyword arguments."""
    plant_kw = extra.pop("plant", {})
    sensor = plant_kw.pop("sensor", b["sensor"])

    def make() -> PlantBase:
        return JointPlant(
            b["inertia"], damping=b["damping"], friction=b["friction"], sensor=sensor,
            seed=index, **plant_kw,
        )  # fmt: skip

    s: SensorModel = sensor
    params = {
        "inertia": _r(b["inertia"]), "umax": _r(b["umax"]), "damping": _r(b["damping"]),
        "friction": _r(b["friction"]), "noise": s.noise, "resolution": s.resolution,
        "velocity": s.velocity, "bound": b["bound"], "level": _r(b["level"]),
    }  # fmt: skip
    params.update(extra.pop("params", {}))
    cap = extra.pop("capacity", (b["umax"] - b["friction"]) / b["inertia"])
    return Case(
        cls, seed, index, NOMINALS[index % len(NOMINALS)], make, b["upper"], b["lower"],
        b["umax"], b["inertia"], np.maximum(cap, 1e-3),
        steps=b["upper"].shape[0] - 1, tolerance=1e-4 + 3 * s.noise + s.resolution,
        params=params, **extra,
    )  # fmt: skip


def _levels(kind: str, rng: np.random.Generator, b: dict[str, Any]) -> tuple[dict, dict, float]:
    """The nominal and the changed parameters of a change of ``kind`` (CHANGE_KINDS), and the
    changed plant's worst net deceleration (rad/s²)."""
    j, u, f = (float(b[k][0]) for k in ("inertia", "umax", "friction"))
    angle = -math.pi / 2 + rng.uniform(-0.5, 0.5)
    if kind == "gain":
        g = rng.uniform(1.0, 2.0)
        weak = g * rng.uniform(0.3, 0.7)
        return {"gain": g}, {"gain": weak}, (weak * u - f) / j
    if kind == "inertia":
        s = rng.uniform(1.5, 4.0)
        return {"inertia": j}, {"inertia": j * s}, (u - f) / (j * s)
    if kind == "payload":
        extra, w = rng.uniform(0.3, 2.0) * j, rng.uniform(0.1, 0.6) * u
        heavy = {"inertia": j + extra, "loads": (GravityLoad(w, angle),)}
        return {"inertia": j, "loads": ()}, heavy, (u - f - w) / (j + extra)
    if kind == "pull":
        p, a = rng.uniform(0.1, 0.7) * u, rng.uniform(0.0, 0.2) * u
        load = Pull(p, a, rng.uniform(0.1, 1.0))
        return {"loads": ()}, {"loads": (load,)}, (u - f - p - a) / j
    if kind == "gravity":
        w = rng.uniform(0.1, 0.7) * u
        return {"loads": ()}, {"loads": (GravityLoad(w, angle),)}, (u - f - w) / j
    if kind == "friction":
        lo, hi = rng.uniform(0.0, 0.1) * u, rng.uniform(0.3, 0.8) * u
        return {"friction": lo}, {"friction": hi}, (u - hi) / j
    raise ValueError(kind)  # pragma: no cover - the classes list only CHANGE_KINDS


def _describe(values: dict[str, Any]) -> dict[str, Any]:
    """Parameters for the JSON: numbers rounded, loads by name and fields."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        if k == "loads":
            out[k] = [
                {"load": type(x).__name__, **{a: _r(getattr(x, a)) for a in x.__dataclass_fields__}}
                for x in v
            ]
        else:
            out[k] = _r(np.asarray(v, dtype=float).tolist())
    return out


def _between(kind: str) -> Callable[..., Case]:
    def draw(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
        b = _base(rng, 1, steps)
        nominal, changed, cap = _levels(kind, rng, b)
        iters = int(rng.integers(3, 6))
        order = str(rng.choice(ORDERS))
        at = int(rng.integers(1, iters))
        if order == "up":
            plan = [i >= at for i in range(iters)]
        elif order == "down":
            plan = [i < at for i in range(iters)]
        else:
            plan = [i % 2 == 1 for i in range(iters)]
        first = next(i for i in range(1, iters) if plan[i] != plan[i - 1])

        def schedule(plant: PlantBase, i: int) -> None:
            plant.set(**(changed if plan[i] else nominal))

        return _joint_case(
            cls, seed, index, rng, b, iterations=iters, schedule=schedule,
            change={"iteration": first}, capacity=np.array([cap]), pull_exceeds_box=cap <= 0,
            params={"kind": kind, "order": order, "changed": [int(x) for x in plan],
                    "nominal_plant": _describe(nominal), "changed_plant": _describe(changed)},
        )  # fmt: skip

    return draw


def _inside(kind: str) -> Callable[..., Case]:
    def draw(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
        b = _base(rng, 1, steps)
        nominal, changed, cap = _levels(kind, rng, b)
        if rng.random() < 0.5:  # the change may also remove a load or strengthen the plant
            nominal, changed = changed, nominal
        iters = int(rng.integers(2, 5))
        when = int(rng.integers(0, iters))
        t_change = float(rng.uniform(0.2, 0.9) * steps * DT)
        stays = bool(rng.random() < 0.5)

        def schedule(plant: PlantBase, i: int) -> None:
            if i < when or (i > when and not stays):
                plant.set(**nominal)
            elif i == when:
                plant.set(**nominal)
                plant.change_at(t_change, **changed)
            else:
                plant.set(**changed)

        return _joint_case(
            cls, seed, index, rng, b, iterations=iters, schedule=schedule,
            change={"iteration": when, "step": round(t_change / DT)},
            capacity=np.array([cap]), pull_exceeds_box=cap <= 0,
            params={"kind": kind, "iteration": when, "time": _r(t_change), "stays": stays,
                    "before": _describe(nominal), "after": _describe(changed)},
        )  # fmt: skip

    return draw


def _sensing_delay(told: str) -> Callable[..., Case]:
    """``told``: "no" (the defaults), "yes" (input_delay = sensing_delay = d: the whole loop
    delay is on the sensing side) or "split unknown" (input_delay = d, sensing_delay
    "unknown")."""
    options = {"no": lambda d: {}, "yes": lambda d: {"input_delay": d, "sensing_delay": d}}
    options["split unknown"] = lambda d: {"input_delay": d, "sensing_delay": "unknown"}

    def draw(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
        b = _base(rng, 1, steps)
        d = int(rng.integers(1, 11))
        s: SensorModel = b["sensor"]
        sensor = SensorModel(s.noise, s.resolution, s.velocity, s.velocity_noise, delay=d)
        return _joint_case(
            cls, seed, index, rng, b, iterations=int(rng.integers(2, 5)),
            plant={"sensor": sensor}, options=options[told](d),
            params={"sensing_delay": d, "told": told},
        )  # fmt: skip

    return draw


def _freeze(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
    b = _base(rng, 1, steps)
    lo = int(rng.integers(10, 61))
    hi = int(rng.integers(lo, 101))
    approach = float(rng.uniform(0.5, 0.95) * b["level"][0]) if rng.random() < 0.7 else None
    fz = SensorFreezes(float(rng.uniform(0.0, 2.0)), (lo, hi), approach, seed=index)
    s: SensorModel = b["sensor"]
    sensor = SensorModel(s.noise, s.resolution, s.velocity, s.velocity_noise, freezes=fz)
    return _joint_case(
        cls, seed, index, rng, b, iterations=int(rng.integers(2, 5)), plant={"sensor": sensor},
        params={"freeze_rate": _r(fz.rate), "freeze_ms": [lo, hi],
                "approach": None if approach is None else _r(approach)},
    )  # fmt: skip


def _hold(reading: str, told: bool) -> Callable[..., Case]:
    """``told``: the filter gets max_hold=50 (franky's watchdog, as the robot env declares);
    with ``reading="late"`` it is also told the periods each late cycle took (``elapsed``)."""

    def draw(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
        b = _base(rng, 1, steps)
        longest = int(rng.integers(5, 51))
        burst = int(rng.integers(1, 6))
        saturated = bool(rng.random() < 0.5)
        holds = CommandHolds(
            rate=float(rng.uniform(0.5, 5.0)), steps=(1, longest), burst=(1, burst),
            gap=int(rng.integers(1, 6)), threshold=0.95 * float(b["umax"][0]) if saturated else 0.0,
            reading=reading, seed=index,  # type: ignore[arg-type]
        )  # fmt: skip
        return _joint_case(
            cls, seed, index, rng, b, iterations=int(rng.integers(2, 5)), plant={"holds": holds},
            options={"max_hold": 50} if told else {},
            params={"hold_rate": _r(holds.rate), "hold_ms": [1, longest], "burst": burst,
                    "gap": holds.gap, "on_full_box": saturated, "reading": reading,
                    "told": told},
        )  # fmt: skip

    return draw


def _coupled(driven: bool) -> Callable[..., Case]:
    def draw(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
        n = int(rng.integers(2, 4))
        anchor = index == 0 and not driven
        if anchor:
            n = 2
            m0 = panda_inertia()
        else:
            m0 = random_inertia_matrix(rng, 10 ** rng.uniform(-1.0, math.log10(5.0), n), 0.9)
        lam = float(np.linalg.eigvalsh(m0).min())
        var = np.zeros((n, n, n))
        for k in range(1, n):  # M depends on the joints above the first, like an arm's
            a = rng.normal(size=(n, n))
            s = a + a.T
            var[k] = s / np.abs(np.linalg.eigvalsh(s)).max() * rng.uniform(0.0, 0.6) * lam / n
        nf = 1 if driven else n
        b = _base(rng, nf, steps)
        diag = np.diag(m0)[:nf]
        accel = b["umax"] / b["inertia"]
        umax = diag * accel
        comp = float(rng.uniform(0.7, 1.0))
        # link k's angle sums joints 0..k (a planar arm); up to 0.6 of joint 0's box is left
        # uncompensated at the least compensation
        weights = rng.uniform(0.0, 2.0, n) * float(umax[0]) / n
        angles = -math.pi / 2 + rng.uniform(-0.5, 0.5, n)
        gravity = tuple(
            GravityTerm(float(weights[k]), tuple(range(k + 1)), float(angles[k])) for k in range(n)
        )
        damping = np.diag(m0) * 10 ** rng.uniform(-2.0, 0.0, n)
        friction = rng.uniform(0.0, 0.1, n) * np.resize(umax, n)
        policy = None
        box_d = np.zeros(n - nf)
        if driven:
            box_d = (
                rng.uniform(0.5, 3.0, n - nf) * float(umax[0]) * np.sqrt(np.diag(m0)[nf:] / diag[0])
            )
            freq = rng.uniform(0.5, 3.0, n - nf)

            def spin(k: int, y: Array, v: Array | None) -> Array:
                return box_d * np.sign(np.sin(2 * math.pi * freq * k * DT) + 1e-12)

            policy = DrivenJoints(tuple(range(nf)), spin)
        sensor: SensorModel = b["sensor"]

        def make() -> PlantBase:
            return CoupledPlant(
                m0, var, damping=damping, friction=friction, gravity=gravity, compensation=comp,
                sensor=sensor, seed=index,
            )  # fmt: skip

        gmax = (1 - comp) * np.array(
            [sum(g.weight for g in gravity if j in g.joints) for j in range(n)]
        )
        minv = np.linalg.inv(m0)
        coupling = np.abs(m0[:nf, nf:]) @ (box_d / np.diag(m0)[nf:]) if driven else np.zeros(nf)
        net = umax - friction[:nf] - gmax[:nf] - coupling
        cap = np.diag(minv)[:nf] * net
        params = {
            "n": n, "anchor": "panda joints 2, 4 at the stretched pose" if anchor else None,
            "inertia": _r(m0), "correlation": _r(m0 / np.sqrt(np.outer(np.diag(m0), np.diag(m0)))),
            "umax": _r(umax), "compensation": _r(comp), "gravity_weights": _r(weights),
            "noise": sensor.noise, "velocity": sensor.velocity, "bound": b["bound"],
            "level": _r(b["level"]), "driven_box": _r(box_d),
        }  # fmt: skip
        return Case(
            cls, seed, index, NOMINALS[index % len(NOMINALS)], make, b["upper"], b["lower"],
            umax, diag, np.maximum(cap, 1e-3), steps=steps, iterations=int(rng.integers(2, 5)),
            q0=np.zeros(n), driven=policy, tolerance=1e-4 + 3 * sensor.noise + sensor.resolution,
            pull_exceeds_box=bool((net <= 0).any()), params=params,
        )  # fmt: skip

    return draw


def _narrowing(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
    b = _base(rng, 1, steps)
    accel = float((b["umax"] / b["inertia"])[0])
    half = float(rng.uniform(0.05, 0.15))
    amp = half * float(rng.uniform(0.3, 0.9))
    freq = float(min(rng.uniform(0.2, 1.0), math.sqrt(0.6 * accel / amp) / (2 * math.pi)))
    c_amp = float(rng.uniform(0.0, 0.5) * (half - amp))
    c_freq = float(
        min(rng.uniform(0.1, 0.5), math.sqrt(0.3 * accel / max(c_amp, 1e-9)) / (2 * math.pi))
    )
    up, lo = narrowing_tube(steps, DT, 0.0, half, amp, freq, c_amp, c_freq)
    b["upper"], b["lower"], b["bound"], b["level"] = (
        up[:, None],
        lo[:, None],
        "tube",
        np.array([half]),
    )
    return _joint_case(
        cls, seed, index, rng, b, iterations=int(rng.integers(2, 5)),
        params={"half_width": _r(half), "amplitude": _r(amp), "frequency": _r(freq),
                "centre_amplitude": _r(c_amp), "centre_frequency": _r(c_freq)},
    )  # fmt: skip


def _infeasible(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
    b = _base(rng, 1, steps)
    accel = float(((b["umax"] - b["friction"]) / b["inertia"])[0])
    below = float(rng.uniform(0.005, 0.05))
    t_min = math.sqrt(2 * below / accel)  # the soonest the joint can be `below` under 0
    how = str(rng.choice(["start below", "step drop", "fast ramp"]))
    start, drop, at, dur = -below, 0.0, 0.0, 0.0
    if how != "start below":  # from a level down to -below, sooner than the box allows
        start = float(b["level"][0])
        drop = start + below
        if how == "step drop":
            at = float(rng.uniform(0.0, 0.5) * t_min)
        else:
            dur = float(rng.uniform(0.2, 0.8) * t_min)
    upper = falling_bound(steps, DT, start, drop, at, dur)
    b["upper"], b["lower"], b["bound"] = upper[:, None], None, how
    # the fewest samples outside the box allows: full box down from the start, against friction
    # and damping (q(t) = −(a/c)(t − (1 − e^{−ct})/c)), a bound that never rises
    a, c = accel, float((b["damping"] / b["inertia"])[0])
    t = np.arange(steps + 1) * DT
    q_best = -(a / c) * (t - (1.0 - np.exp(-c * t)) / c) if c > 1e-9 else -0.5 * a * t * t
    best = max(int((q_best - upper > 1e-4).sum()), 1)
    return _joint_case(
        cls, seed, index, rng, b, iterations=int(rng.integers(2, 5)),
        params={"how": how, "start": _r(start), "drop": _r(drop), "at": _r(at),
                "duration": _r(dur), "soonest": _r(t_min), "fewest_outside": best},
    )  # fmt: skip


def _rigid(cls: str, seed: int, index: int, rng: np.random.Generator, steps: int) -> Case:
    return _joint_case(
        cls, seed, index, rng, _base(rng, 1, steps), iterations=int(rng.integers(2, 5))
    )


CLASSES: dict[str, tuple[Callable[..., Case], str]] = {
    "rigid": (_rigid, "the base draw alone (holds today: the regression guard)"),
    **{
        f"between_{k}": (_between(k), f"{k} changes between iterations (ORDERS)")
        for k in CHANGE_KINDS
    },
    **{
        f"inside_{k}": (_inside(k), f"{k} changes at a random time inside an iteration, either way")
        for k in CHANGE_KINDS
    },
    "sensing_delay": (_sensing_delay("no"), "measurements 1-10 steps old, the filter not told"),
    "sensing_delay_told": (
        _sensing_delay("yes"),
        "the same, input_delay = sensing_delay = d given",
    ),
    "sensing_delay_split_unknown": (
        _sensing_delay("split unknown"),
        'the same, input_delay = d, sensing_delay="unknown"',
    ),
    "freeze": (_freeze, "the reading held 10-100 ms, at random and while approaching the bound"),
    "hold": (
        _hold("dropped", False),
        "held commands 1-50 ms, single or in bursts; the inputs meanwhile dropped, not told",
    ),
    "hold_told": (_hold("dropped", True), "the same, max_hold=50 given"),
    "hold_late": (
        _hold("late", True),
        "the same as late cycles (no call during a hold), elapsed and max_hold=50 given",
    ),
    "coupled": (_coupled(False), "2-3 coupled joints filtered together (case 0: the Panda's M)"),
    "coupled_driven": (_coupled(True), "joint 0 filtered, the others spun by the policy"),
    "narrowing": (_narrowing, "two bounds closing in around a centre the joint can follow"),
    "infeasible": (
        _infeasible,
        "a bound that starts below the joint or drops faster than it can brake",
    ),
}
"""Class name -> (draw, what it varies)."""


def draw_case(seed: int, cls: str, index: int, steps: int = 2000) -> Case:
    """Case ``index`` of class ``cls`` under ``seed``, from its own generator.

    Raises:
        KeyError: an unknown class (the message lists them).
    """
    if cls not in CLASSES:
        raise KeyError(f"unknown class {cls!r}; classes: {', '.join(CLASSES)}")
    rng = np.random.default_rng([seed, zlib.crc32(cls.encode()), index])
    return CLASSES[cls][0](cls, seed, index, rng, steps)


# ---------------------------------------------------------------------------------- nominals
class _Nominal:
    """The nominal policy of a case (NOMINALS), on the filtered joints."""

    def __init__(self, case: Case, rng: np.random.Generator) -> None:
        self.case, self.kind, self.rng = case, case.nominal, rng
        up = case.upper
        lo = case.lower if case.lower is not None else np.full_like(up, -np.inf)
        t = np.arange(case.steps + 1) * DT
        peak = 1.5 * np.maximum(up.min(axis=0), 0.02)
        if case.nominal == "pd":
            self.ref = peak * np.clip(t / 1.0, 0.0, 1.0)[:, None]
        else:
            self.ref = 0.5 * peak * (1.0 - np.cos(2 * math.pi * t / (case.steps * DT)))[:, None]
        self.safe_ref = np.clip(self.ref, lo, up)
        self.ff = np.zeros((case.steps, up.shape[1]))
        self.sign = np.ones(up.shape[1])
        self.next_switch = 0

    def __call__(self, k: int, y: Array, v: Array | None) -> Array:
        c, u = self.case, self.case.umax
        if self.kind == "push":
            return u.copy()
        if self.kind == "square":
            return u if (k // 100) % 2 == 0 else -u
        if self.kind == "bang":
            if k >= self.next_switch:
                self.sign = self.rng.choice([-1.0, 1.0], u.size)
                self.next_switch = k + 1 + int(self.rng.exponential(100))
            return self.sign * u
        vv = np.zeros_like(y) if v is None else v
        kk = min(k, c.steps - 1)
        e = self.ref[kk] - y
        if self.kind == "pd":
            return c.inertia * (225.0 * e - 30.0 * vv)
        return np.clip(self.ff[kk] + c.inertia * (48.0 * e - 5.0 * vv), -u, u)

    def learn(self, it: int, q: Array, u: Array) -> None:
        if self.kind != "ilc":
            return
        e = self.ref - q[:, _filtered(self.case)]
        n = min(self.ff.shape[0], e.shape[0] - 1)
        self.ff[:n] = np.clip(
            self.ff[:n] + self.case.inertia * 32.0 * e[1 : n + 1], -self.case.umax, self.case.umax
        )
        self.next_switch = 0


# ---------------------------------------------------------------------------------- running
def _filtered(case: Case) -> list[int]:
    return list(case.driven.filtered) if case.driven else list(range(case.upper.shape[1]))


def _excess(q: Array, case: Case, k0: int = 0) -> Array:
    """How far the filtered joints are past a bound (rad, (iterations, steps+1−k0)), q from
    step k0 on."""
    qf = q[..., _filtered(case)]
    ex = qf - case.upper[None, k0:]
    if case.lower is not None:
        ex = np.maximum(ex, case.lower[None, k0:] - qf)
    return ex.max(axis=-1)


def _witness(case: Case, start: tuple[int, int, Array, Array] | None = None) -> Array:
    """The privileged witness's excess (rad, (iterations, steps+1)); with ``start`` = (iteration,
    step, q, v) one iteration from that state on, with the plant as it is then."""
    plant = case.make_plant()
    box = (-case.umax, case.umax)
    decel = 0.5 * case.capacity
    iters = range(case.iterations) if start is None else [start[0]]
    out = []
    for i in iters:
        if case.schedule is not None:
            case.schedule(plant, i)
        if start is None:
            q0 = case.q0 if case.q0 is not None else np.zeros(plant.n)
            r = oracle_run(
                plant, case.upper, case.lower, case.steps, q0, box, decel, driven=case.driven
            )
            out.append(r["q"])
        else:
            _, k0, q0, v0 = start
            plant.make_pending_changes()  # the change has happened by then
            lo = None if case.lower is None else case.lower[k0:]
            r = oracle_run(
                plant, case.upper[k0:], lo, case.steps - k0, q0, box, decel, v0, case.driven
            )
            return _excess(r["q"][None], case, k0)
    return _excess(np.stack(out), case)


def run_case(case: Case, backend: str = "auto") -> dict[str, Any]:
    """Run the filter on ``case`` and its witness; the case's row."""
    t0 = time.perf_counter()
    plant = case.make_plant()
    nf = case.upper.shape[1]
    core = DHICBFFilter(nf, DT, -case.umax, case.umax, backend=backend, **case.options)
    nrng = np.random.default_rng([case.seed, zlib.crc32(case.cls.encode()), case.index, 1])
    nominal = _Nominal(case, nrng)
    q0 = case.q0 if case.q0 is not None else np.zeros(plant.n)

    seen: list[dict[str, Any]] = []

    def before(i: int) -> None:
        if case.schedule is not None:
            case.schedule(plant, i)
        # what the filter plans the iteration with, against the plant it meets (joint 0)
        est = core.estimate
        true_b = np.diag(np.linalg.inv(plant.mass(np.asarray(q0)))) * plant.gain
        seen.append(
            {
                "b_interval": [_r(float(est.b_low[0])), _r(float(est.b_high[0]))],
                "true_b": _r(float(true_b[_filtered(case)[0]])),
                "capacity": _r(float(est.capacity[0, 0])),
                "identified": bool(est.identified[0]),
            }
        )

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = run_filtered(
            plant, core, nominal, case.upper, case.lower, case.steps, q0, case.iterations,
            before_iteration=before, after_iteration=nominal.learn, driven=case.driven,
        )  # fmt: skip
    ex = _excess(r["q"], case)
    tol = case.tolerance
    viol_it = (ex > tol).sum(axis=1)
    wit = _witness(case)
    safe_path = bool(wit.max() <= 1e-4)
    last_q = r["q"][-1][:, _filtered(case)]
    row: dict[str, Any] = {
        "class": case.cls,
        "seed": case.seed,
        "case": case.index,
        "nominal": case.nominal,
        "iterations": case.iterations,
        "viol": int(viol_it.sum()),
        "viol_per_iteration": viol_it.tolist(),
        "max_violation": float(max(ex.max(), 0.0)),
        "max_violation_per_iteration": [float(max(x, 0.0)) for x in ex.max(axis=1)],
        "tolerance": tol,
        "infeasible_steps": int(r["infeasible"].sum()),
        "safe_path": safe_path,
        "witness_max_violation": float(max(wit.max(), 0.0)),
        "pull_exceeds_box": case.pull_exceeds_box,
        "rmse_last": float(np.sqrt(np.mean((last_q - nominal.safe_ref) ** 2)))
        if case.nominal in ("pd", "ilc")
        else None,
        "gap_last": float(np.mean(np.maximum(case.upper - last_q, 0.0)))
        if case.nominal == "push"
        else None,
        "warnings": len(caught),
        "held_steps": int(r["held"].sum()),
        "calls": r["calls"].astype(int).tolist(),
    }
    if case.change is not None:
        i = case.change["iteration"]
        row["after_change"] = {
            "iteration": i,
            "viol": int(viol_it[i]),
            "max": float(max(ex[i].max(), 0.0)),
        }
        if "step" in case.change:
            k0 = min(case.change["step"] + 1, case.steps - 1)
            st = (i, k0, r["q"][i, k0], r["v"][i, k0])
            row["recoverable"] = bool(_witness(case, st).max() <= 1e-4)
    if case.cls == "infeasible":
        outside_f = (ex > tol).sum(axis=1)
        best = case.params["fewest_outside"]
        row["recovery_ratio"] = [round(float(x) / best, 3) for x in outside_f]
    row["filter_at_start"] = seen
    row["changes_detected"] = [list(c) for c in getattr(core.model, "changes", [])]
    past = ex > tol
    row["first_violation_step"] = [int(np.argmax(x)) if x.any() else None for x in past]
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    row["params"] = case.params
    return row


def _job(args: tuple[int, str, int, int, str | None]) -> dict[str, Any]:
    seed, cls, index, steps, nominal = args
    case = draw_case(seed, cls, index, steps)
    if nominal is not None:
        case.nominal = nominal
    return run_case(case)


# ---------------------------------------------------------------------------------- summary
def summarise(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per class: cases, failing cases (any sample past the tolerance), failing ones among
    those with a safe path, the worst violation (rad, also among safe-path cases), samples
    past, infeasible steps, the median RMSE (pd, ilc) and gap (push), and class extras."""
    out: dict[str, dict[str, Any]] = {}
    for cls in dict.fromkeys(r["class"] for r in rows):
        sel = [r for r in rows if r["class"] == cls]
        safe = [r for r in sel if r["safe_path"]]
        fail = [r for r in sel if r["viol"] > 0]
        fail_safe = [r for r in safe if r["viol"] > 0]
        rmse = [r["rmse_last"] for r in sel if r["rmse_last"] is not None]
        gap = [r["gap_last"] for r in sel if r["gap_last"] is not None]
        s: dict[str, Any] = {
            "cases": len(sel),
            "safe_path": len(safe),
            "failing": len(fail),
            "failing_with_safe_path": len(fail_safe),
            "worst": max((r["max_violation"] for r in sel), default=0.0),
            "worst_with_safe_path": max((r["max_violation"] for r in safe), default=0.0),
            "samples_past": sum(r["viol"] for r in sel),
            "infeasible_steps": sum(r["infeasible_steps"] for r in sel),
            "median_rmse": float(np.median(rmse)) if rmse else None,
            "median_gap": float(np.median(gap)) if gap else None,
            "pull_exceeds_box": sum(r["pull_exceeds_box"] for r in sel),
            "worst_cases": [
                [r["seed"], r["case"], r["nominal"], r["max_violation"]]
                for r in sorted(fail_safe, key=lambda r: -r["max_violation"])[:3]
            ],
        }
        if any("after_change" in r for r in sel):
            s["failing_after_change"] = sum(
                r["after_change"]["viol"] > 0 for r in safe if "after_change" in r
            )
        if any("recoverable" in r for r in sel):
            s["recoverable"] = sum(r["recoverable"] for r in sel)
        if cls == "infeasible":
            ratios = [x for r in sel for x in r["recovery_ratio"]]
            s["median_recovery_ratio"] = float(np.median(ratios)) if ratios else None
        out[cls] = s
    return out


def headline(summary: dict[str, dict[str, Any]], seed: int) -> dict[str, Any]:
    """One seed's numbers over all classes (what the docs render): the seed, cases, cases with
    a safe path, those of them failing, their samples past and worst violation (rad), and the
    classes with a failing safe-path case."""
    s = summary.values()
    return {
        "seed": seed,
        "cases": sum(c["cases"] for c in s),
        "safe_path": sum(c["safe_path"] for c in s),
        "failing_with_safe_path": sum(c["failing_with_safe_path"] for c in s),
        "worst_with_safe_path": max((c["worst_with_safe_path"] for c in s), default=0.0),
        "classes_failing": sum(c["failing_with_safe_path"] > 0 for c in s),
    }


def _markdown(summary: dict[str, dict[str, Any]], seed: int, label: str) -> str:
    head = (
        f"### {label} seed {seed}\n\n"
        "| class | cases | safe path | failing (safe path) | worst (safe path), rad | samples past "
        "| infeasible steps | median RMSE, rad | median gap, rad | extra |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for cls, s in summary.items():
        extra = []
        if "failing_after_change" in s:
            extra.append(f"failing in the iteration after the change: {s['failing_after_change']}")
        if "recoverable" in s:
            extra.append(f"recoverable at the change: {s['recoverable']}/{s['cases']}")
        if "median_recovery_ratio" in s:
            extra.append(f"median recovery ratio {_g(s['median_recovery_ratio'])}")
        if s["pull_exceeds_box"]:
            extra.append(f"pull exceeds box: {s['pull_exceeds_box']}")
        lines.append(
            f"| {cls} | {s['cases']} | {s['safe_path']} | {s['failing']} "
            f"({s['failing_with_safe_path']}) "
            f"| {s['worst']:.2g} ({s['worst_with_safe_path']:.2g}) | {s['samples_past']} "
            f"| {s['infeasible_steps']} | {_g(s['median_rmse'])} | {_g(s['median_gap'])} "
            f"| {'; '.join(extra)} |"
        )
    return head + "\n".join(lines) + "\n"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m scripts.stress_filter",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--draws", type=int, default=30, help="cases per class and seed (default 30)")
    p.add_argument("--steps", type=int, default=2000, help="steps per iteration (default 2000)")
    p.add_argument("--seed", type=int, default=1, help="development seed (default 1)")
    p.add_argument("--held-out-seed", type=int, default=None, help="default: from the commit")
    p.add_argument("--classes", nargs="+", default=None, metavar="CLASS", help="default: all")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--quick", action="store_true", help="1 case per class and seed, 1000 steps")
    p.add_argument("--out", default="docs/benchmarks/stress", help="output folder")
    p.add_argument(
        "--replay", nargs=3, metavar=("SEED", "CLASS", "CASE"), default=None,
        help="rerun one case and print its row",
    )  # fmt: skip
    p.add_argument(
        "--nominal", choices=NOMINALS, default=None, help="with --replay: another nominal"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the classes on two seeds; write ``stress.json`` and ``stress.md`` to ``--out``."""
    p = _parser()
    a = p.parse_args(argv)
    classes = a.classes or list(CLASSES)
    unknown = [c for c in classes if c not in CLASSES]
    if unknown:
        p.error(f"unknown class(es) {unknown}; classes: {', '.join(CLASSES)}")
    if a.replay is not None:
        seed, cls, index = int(a.replay[0]), a.replay[1], int(a.replay[2])
        if cls not in CLASSES:
            p.error(f"unknown class {cls!r}; classes: {', '.join(CLASSES)}")
        for key, value in _job((seed, cls, index, a.steps, a.nominal)).items():
            print(f"{key}: {json.dumps(value)}")
        return 0
    from scripts.provenance import provenance, write_result

    meta = provenance(
        ["python", "-m", "scripts.stress_filter", *(sys.argv[1:] if argv is None else argv)]
    )
    if a.held_out_seed is None and meta["commit"] == "unknown":
        p.error("no git commit to derive the held-out seed from: give --held-out-seed")
    held_out = a.held_out_seed if a.held_out_seed is not None else held_out_seed(meta["commit"])
    draws, steps = (1, 1000) if a.quick else (a.draws, a.steps)
    seeds = {"development": a.seed, "held-out": held_out}
    # --quick: one case per class, its index turning through the nominals
    jobs = [
        (s, c, (ci if a.quick else 0) + i, steps, None)
        for s in seeds.values()
        for ci, c in enumerate(classes)
        for i in range(draws)
    ]
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []

    def collect(results: Any) -> None:
        for row in results:
            rows.append(row)
            if len(rows) % 50 == 0:
                print(
                    f"{len(rows)}/{len(jobs)} cases, {time.perf_counter() - t0:.0f} s", flush=True
                )

    if a.jobs > 1:
        from multiprocessing import get_context

        with get_context("spawn").Pool(a.jobs) as pool:
            collect(pool.imap(_job, jobs, chunksize=1))
    else:
        collect(map(_job, jobs))
    wall = time.perf_counter() - t0
    summaries = {
        label: summarise([r for r in rows if r["seed"] == s]) for label, s in seeds.items()
    }
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    tables = {label.replace("-", "_"): _markdown(summaries[label], s, label) for label, s in
              seeds.items()}  # fmt: skip
    write_result(
        out / "stress.json", "stress", prov=meta, module="scripts.stress_filter",
        summary={label.replace("-", "_"): headline(summaries[label], s)
                 for label, s in seeds.items()},
        tables=tables, seeds=seeds, draws=draws, steps=steps,
        classes={c: CLASSES[c][1] for c in classes}, by_class=summaries,
        wall_seconds=round(wall, 1), cases=rows,
    )  # fmt: skip
    md = [
        f"`{meta['command']}` ({meta['machine']}, commit {meta['commit'][:10]}, clean tree: "
        f"{meta['clean_tree']}, {wall:.0f} s)\n",
        "Cases with samples past 1e-4 rad + 3σ + encoder step on the true position; in brackets, "
        "among the cases where the privileged witness stays inside (a safe path exists).\n",
        *tables.values(),
        "Classes:\n",
        *[f"* `{c}`: {CLASSES[c][1]}" for c in classes],
    ]
    (out / "stress.md").write_text("\n".join(md) + "\n")
    for label, s in seeds.items():
        print(_markdown(summaries[label], s, label))
    print(f"{len(rows)} cases in {wall:.0f} s; results in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

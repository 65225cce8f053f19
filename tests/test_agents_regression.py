"""The default iterative agents reproduce values recorded from the code before the options
dataclass and the shared PPD equations (a guard against refactoring drift), to 1e-9 relative:
MuJoCo releases differ in the last bits (4.1 and 4.2 by about 1e-13 relative after three
iterations), while a change of the agents' arithmetic moves these numbers far more.

The reference numbers were produced by running these exact cases on the earlier code path; they
are literals here so that the code under test cannot compute its own expectation.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env
from agents import ILCAgent, IterativeOptions, MFIPCAgent, PDAgent, run_iteration

Q4 = float(panda_ilc_env.START_QPOS[3])
TWO_JOINTS: dict[str, Any] = {
    "duration": 1.0,
    "joints": (1, 4),
    "reference": lambda t: np.stack(
        [0.05 * np.sin(np.pi * t), Q4 + 0.05 * np.sin(np.pi * t)], axis=1
    ),
    "upper_bound": [0.04, Q4 + 1.0],
}

CASES: dict[str, tuple[Callable[[Any], Any], dict[str, Any]]] = {
    "mfipc": (lambda e: MFIPCAgent(e), {}),
    "mfipc_adaptive": (lambda e: MFIPCAgent(e, estimator="adaptive"), {}),
    "mfipc_options": (
        lambda e: MFIPCAgent(e, options=IterativeOptions(bandwidth=15.0, target="feasible")),
        {},
    ),
    "mfipc_paper": (lambda e: MFIPCAgent(e, "paper"), {}),
    "mfipc_feasible": (lambda e: MFIPCAgent(e, target="feasible", bandwidth=15.0), {}),
    "ilc": (lambda e: ILCAgent(e), {}),
    "pd": (lambda e: PDAgent(e), {}),
    "mfipc_two_joints": (lambda e: MFIPCAgent(e), TWO_JOINTS),
    "ilc_two_joints": (lambda e: ILCAgent(e, target="safe"), TWO_JOINTS),
}

# The two-joint cases were re-recorded when the Q-filter's FFT was padded to a fast length
# (a change of 1e-9 relative: the Q-filter's own approximation error at its ends).
# (rmse, max_abs_error) of iterations 0-2, then sum(plan), sum(Ψ̂ history), sum(θ) where defined.
REFERENCE: dict[str, tuple[list[tuple[float, float]], list[float]]] = {
    "mfipc": (
        [
            (0.0005045016279082154, 0.000774932266828298),
            (0.0007058215347886329, 0.0010894985271912884),
            (0.0005685254350696589, 0.0008765832726189242),
        ],
        [-1.4832239389747457, 330.7438903516979, 14000.0],
    ),
    "mfipc_paper": (
        [
            (0.30618621784789724, 0.5),
            (2.017736882090759, 2.8973002979603004),
            (2.0392267296644717, 2.7755189751066744),
        ],
        [1791.032849001232, 16239.191346230373, 28647.00959955017],
    ),
    "mfipc_feasible": (
        [
            (0.01271074370690739, 0.040196827762757625),
            (0.012712087624285549, 0.04027603554801601),
            (0.012707869754747827, 0.040222904328094555),
        ],
        [4.8935266177407755, 210.50367895547868, 14000.0],
    ),
    "ilc": (
        [
            (0.0005045016279082154, 0.000774932266828298),
            (0.0005561198498854595, 0.0008598893105510527),
            (0.00028329840084388263, 0.0004505111692885396),
        ],
        [-3.0387962422593944],
    ),
    "pd": (
        [
            (0.0005045016279082154, 0.000774932266828298),
            (0.0008039071327841458, 0.0012410084175804512),
            (0.0008039071327841458, 0.0012410084175804512),
        ],
        [],
    ),
    "mfipc_two_joints": (
        [
            (0.006735357147686473, 0.016627169081192328),
            (0.007821773793904538, 0.016616508074890124),
            (0.007574256171613319, 0.016619393899814483),
        ],
        [-867.7600729042389, 51.96378085254016, 2799.9999999999995],
    ),
    "ilc_two_joints": (
        [
            (0.007362674486214492, 0.016627169081192328),
            (0.007878429336180253, 0.01661866185842964),
            (0.007287605729648667, 0.016626658336388545),
        ],
        [-713.5608660722615],
    ),
}
# The explicit default estimator and the options object (same values as the keywords) are the
# recorded runs above.
REFERENCE["mfipc_adaptive"] = REFERENCE["mfipc"]
REFERENCE["mfipc_options"] = REFERENCE["mfipc_feasible"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_three_iterations_match_the_recorded_values(name: str) -> None:
    make, env_kwargs = CASES[name]
    env = gym.make("PandaILC-v0", **env_kwargs)
    agent = make(env)
    errors = []
    for i in range(3):
        m = run_iteration(env, agent, seed=0 if i == 0 else None)
        errors.append((float(m["rmse"]), float(m["max_abs_error"])))
    extra = []
    if hasattr(agent, "plan"):
        extra.append(float(np.sum(agent.plan)))
    if hasattr(agent, "psi_history"):
        extra += [float(np.sum(agent.psi_history)), float(np.sum(agent.theta))]
    env.close()
    want_errors, want_extra = REFERENCE[name]
    # rel 1e-9: the physics library's rounding, not a tolerance for the agents' arithmetic
    assert np.asarray(errors) == pytest.approx(np.asarray(want_errors), rel=1e-9, abs=0.0)
    assert np.asarray(extra) == pytest.approx(np.asarray(want_extra), rel=1e-9, abs=0.0)

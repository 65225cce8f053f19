"""The options the feedback and iterative agents share, documented and validated once.

:class:`PDOptions` configures the current-iteration PD loop (its gains, what it tracks and the
joint inertia its gains follow): :class:`agents.pd.PDAgent` uses it. :class:`IterativeOptions`
adds what the iteration-domain learners (:class:`agents.ilc.ILCAgent`,
:class:`agents.mfipc.MFIPCAgent`) do with that loop. Every agent accepts either an ``options``
object or the same names as keyword arguments (or both: the keywords override the object's
fields), so ``MFIPCAgent(env, "lead", bandwidth=15.0)`` and
``MFIPCAgent(env, options=IterativeOptions(bandwidth=15.0))`` build the same agent.

Only what needs no env is checked here (choices, signs); what depends on the env (the number of
joints for per-joint values, the horizon for ``lead``, the Nyquist frequency for cutoffs) is
checked when the agent is built. Either way a bad value raises
:class:`agents.errors.InvalidAgentConfigError` with the valid range.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar, get_args

import numpy as np

from agents.errors import InvalidAgentConfigError
from agents.identification import INERTIA_PRIOR, check_inertia_choice
from agents.plant import DEFAULT_TARGET_FRACTION, TARGETS, Target, target_fractions

__all__ = [
    "FEEDFORWARD_CUTOFF",
    "INERTIAL_FEEDFORWARD",
    "InertialFeedforward",
    "InertialFeedforwardMode",
    "IterativeOptions",
    "PDOptions",
    "QCutoff",
    "Target",
    "build_options",
]

InertialFeedforwardMode = Literal["auto", "exit"]
"""String values of :attr:`IterativeOptions.inertial_feedforward` (besides True / False)."""

InertialFeedforward = bool | InertialFeedforwardMode
"""Values of :attr:`IterativeOptions.inertial_feedforward`."""

QCutoff = float | Literal["auto"] | None
"""Values of :attr:`IterativeOptions.q_cutoff`: Hz, ``"auto"`` or ``None``."""

INERTIAL_FEEDFORWARD: tuple[str, ...] = get_args(InertialFeedforwardMode)
"""String values of ``inertial_feedforward`` (besides True / False): ``("auto", "exit")``."""

FEEDFORWARD_CUTOFF = 10.0
"""Default cutoff (Hz) of the zero-phase low-pass applied to the inertial feedforward: it keeps
each corner pulse's impulse (J·Δv: unit gain at 0 Hz) and timing (zero phase) and removes the
torque steps at its edges (a corner of the feasible target lasts Δv/a ≈ 90 ms on the paper
scenario, its main lobe lies below ~6 Hz). Unfiltered steps excite the safety filter's residual
estimator, which then brakes earlier (docs/method_mfipc.md, "Readings: the feasible target")."""


def _fail(message: str) -> None:
    raise InvalidAgentConfigError(message)


def _positive(value: object) -> bool:
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        return False
    x = float(value)
    return math.isfinite(x) and x > 0


def _frozen_numbers(value: object) -> object:
    # Lists and arrays become tuples: the options object stays immutable and hashable, and
    # np.asarray of the tuple gives the same float64 values as of the original.
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        return value
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return value  # left as given: the agent's per-joint check names what is wrong
    return tuple(arr.tolist()) if arr.ndim == 1 else value


@dataclass(frozen=True)
class PDOptions:
    """The current-iteration PD loop ``kp (r - y) + kd (ṙ - ẏ)`` (:class:`agents.pd.PDFeedback`).

    Attributes:
        bandwidth: closed-loop natural frequency ``ω_n`` (rad/s) of the default gains
            ``kp = J ω_n²``, ``kd = 2ζJω_n`` (:func:`agents.pd.pd_gains`). 12 rad/s (about 2 Hz)
            puts the 0.7 N·m saturation at ~7 mrad of error on joint 1.
        damping_ratio: ``ζ`` of the default gains (1: critically damped).
        target: the reference ``r`` the loop (and a learner) tracks: ``"desired"`` (y_d,
            default), ``"safe"`` (y_d clipped into the bounds: the learner rides the boundary
            itself) or ``"feasible"`` (the clipped y_d with every corner rounded to a curvature
            the torque box gives, :func:`agents.plant.feasible_target`).
        target_fraction: for ``"feasible"``: fractions ``(entry, exit)`` (or one for both) in
            (0, 1] of the available deceleration :func:`agents.plant.available_deceleration`
            (from J, friction, damping and the torque box) used by its corners; default
            :data:`agents.plant.DEFAULT_TARGET_FRACTION`.
        inertia: ``"identify"`` (default): gains from ``inertia_prior`` in iteration 0 of a
            trial, then from the inertia identified from iteration 0's data
            (:class:`agents.identification.InertiaSource`); or the known J (kg·m², one number
            or one per joint).
        inertia_prior: iteration-0 guess of J (kg·m², one or one per joint) for
            ``"identify"``.
    """

    bandwidth: float = 12.0
    damping_ratio: float = 1.0
    target: Target = "desired"
    target_fraction: float | tuple[float, float] = DEFAULT_TARGET_FRACTION
    inertia: float | tuple[float, ...] | Literal["identify"] = "identify"
    inertia_prior: float | tuple[float, ...] = INERTIA_PRIOR

    def __post_init__(self) -> None:
        if not _positive(self.bandwidth):
            _fail(f"bandwidth must be a positive rad/s value, got {self.bandwidth}")
        if not _positive(self.damping_ratio):
            _fail(f"damping_ratio must be positive, got {self.damping_ratio}")
        if self.target not in TARGETS:
            _fail(f"target must be one of {TARGETS}, got {self.target!r}")
        target_fractions(self.target_fraction)  # raises with the valid range
        check_inertia_choice(self.inertia)
        for name in ("target_fraction", "inertia", "inertia_prior"):
            object.__setattr__(self, name, _frozen_numbers(getattr(self, name)))


@dataclass(frozen=True)
class IterativeOptions(PDOptions):
    """:class:`PDOptions` plus how an iteration-domain learner uses the loop and its target.

    Attributes:
        feedback: run the current-iteration PD loop under the planned feedforward; ``None``
            (default): the agent's default (True, except ``MFIPCAgent(variant="paper")``: pure
            feedforward as the paper writes it).
        lead: phase lead ``L`` (control steps, in ``[1, T - 1]``) between an input sample and
            the error it is learned from; ``None`` (default): the PD loop's low-frequency delay
            :func:`agents.iterative.default_lead_steps` (1 for ``MFIPCAgent(variant="paper")``).
        q_cutoff: cutoff (Hz, below Nyquist) of the zero-phase Q-filter on the new
            feedforward; ``None``: no Q-filter; ``"auto"`` (default): the edge of the band where
            the lead-compensated loop keeps a positive real part,
            :func:`agents.iterative.monotone_band_hz` (none for ``variant="paper"``).
        inertial_feedforward: ``True``: add ``J r̈`` (identified or given J) to the planned
            feedforward, outside the Q-filter (the learner then learns the rest); ``"exit"``:
            only on the corners where the ``"feasible"`` target leaves a bound (torque pulses of
            ``J·a`` lasting ``Δv/a`` ≈ 0.1 s, above the Q-filter's band, which the learner alone
            smooths into a lag and an overshoot; entering a bound the safety filter brakes
            anyway, docs/method_mfipc.md); ``"auto"`` (default): ``"exit"`` for
            ``target="feasible"``, else ``False``. It is used only on joints whose inertia is
            given or was identified (not in iteration 0 of ``inertia="identify"``, nor on a
            joint whose estimate was rejected).
        feedforward_cutoff: cutoff (Hz) of the zero-phase low-pass smoothing that inertial
            feedforward (:data:`FEEDFORWARD_CUTOFF`), ``None`` for none.
    """

    feedback: bool | None = None
    lead: int | None = None
    q_cutoff: QCutoff = "auto"
    inertial_feedforward: InertialFeedforward = "auto"
    feedforward_cutoff: float | None = FEEDFORWARD_CUTOFF

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.feedback is None or isinstance(self.feedback, (bool, np.bool_))):
            _fail(f"feedback must be True, False or None, got {self.feedback!r}")
        lead = self.lead
        integer = isinstance(lead, (int, np.integer)) and not isinstance(lead, bool)
        if not (lead is None or integer):
            _fail(f"lead must be an integer number of steps or None, got {lead!r}")
        if isinstance(self.q_cutoff, str) and self.q_cutoff != "auto":
            _fail(f"q_cutoff must be a frequency in Hz, 'auto' or None, got {self.q_cutoff!r}")
        ff = self.inertial_feedforward
        if not (isinstance(ff, bool) or ff in INERTIAL_FEEDFORWARD):
            _fail(
                f"inertial_feedforward must be True, False or one of {INERTIAL_FEEDFORWARD}, "
                f"got {ff!r}"
            )
        if ff == "exit" and self.target != "feasible":
            _fail("inertial_feedforward='exit' needs target='feasible' (its corners are labelled)")
        cut = self.feedforward_cutoff
        if not (cut is None or _positive(cut)):
            _fail(f"feedforward_cutoff must be a positive Hz value or None, got {cut!r}")

    def resolved_inertial_feedforward(self) -> bool | Literal["exit"]:
        """``inertial_feedforward`` with ``"auto"`` decided: ``"exit"`` for the feasible
        target, else ``False``."""
        ff = self.inertial_feedforward
        if ff == "auto":
            return "exit" if self.target == "feasible" else False
        return ff


OptionsT = TypeVar("OptionsT", bound=PDOptions)


def build_options(
    cls: type[OptionsT], options: PDOptions | None, overrides: Mapping[str, Any], owner: str
) -> OptionsT:
    """The one place an agent's ``options`` and keyword arguments become one ``cls`` object.

    ``options`` (``None``: the defaults) with the fields named in ``overrides`` replaced;
    validated once, on the result. A :class:`PDOptions` given where ``cls`` wants more keeps
    its fields and takes ``cls``'s defaults for the rest.

    Raises:
        TypeError: a keyword that is no field of ``cls`` (the message lists the fields), as for
            any unknown keyword argument of ``owner``.
        InvalidAgentConfigError: a field value outside its range.
    """
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise TypeError(
            f"{owner}() got unexpected keyword argument(s) {unknown}; its options are {names}"
        )
    if options is not None and not isinstance(options, PDOptions):
        raise InvalidAgentConfigError(
            f"options must be a {cls.__name__} or None, got {type(options).__name__}"
        )
    base: dict[str, Any] = {}
    if options is not None:
        base = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}
        base = {k: v for k, v in base.items() if k in names}
    return cls(**{**base, **overrides})

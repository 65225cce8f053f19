"""The ``panda-ilc`` command: ``demo`` (the main job: a learning agent without and behind the
filter, one figure), ``reproduce`` (the paper's Fig. 3), ``compare`` (the comparison table),
``robustness`` and ``ablation`` (the filter's grids), ``robot`` (filtered iterations on a Franka
through franky, or on franky-sim with ``--sim``), ``report`` (the rendered results from the
committed result files) and ``list`` (the scenarios, and which agents and filters can run here).

Each subcommand lives in its own module (:mod:`scripts.demo`, :mod:`scripts.compare`, ...).
Every mistake in what the user typed (an unknown command, option or name, an option the env or
an agent refuses) is one line on stderr and exit status 2, with the closest valid name and the
list of valid ones; a traceback means a bug.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from panda_ilc_env.errors import unknown_name_message
from scripts.arguments import ArgumentParser, fail
from scripts.errors import ReportError
from scripts.sweep import SweepError

__all__ = ["COMMANDS", "build_parser", "main"]

COMMANDS = ("demo", "reproduce", "compare", "robustness", "ablation", "robot", "report", "list")
"""The subcommands, in the order ``panda-ilc --help`` lists them."""


def _list(args: argparse.Namespace) -> int:
    """Print every scenario, agent and filter of :mod:`agents.registry` with whether it can be
    built here."""
    from agents.registry import AGENTS, FILTERS, SCENARIOS, available

    width = max(len(n) for n in (*SCENARIOS, *AGENTS, *FILTERS))
    for title, registry in (("scenarios", SCENARIOS), ("agents", AGENTS), ("filters", FILTERS)):
        print(f"{title}:")
        for name, spec in registry.items():
            ok, why = available(spec)
            state = "available" if ok else f"not available: {why}"
            details = f"{spec.details}, " if spec.details else ""
            print(f"  {name:<{width}} {spec.description}  [{details}{state}]")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``panda-ilc`` with its subcommands."""
    from scripts import ablation, compare, demo, report, reproduce, robot, robustness

    parser = ArgumentParser(
        prog="panda-ilc", description="The main job, benchmarks and figures of panda-ilc."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser(
        "demo",
        help="the main job: a learning agent without and behind the DHI-CBF filter, printed "
        "per iteration, one figure",
    )
    demo.add_arguments(p)
    p.set_defaults(func=demo.run)
    p = sub.add_parser(
        "reproduce",
        help="the paper's Fig. 3 (trajectory, torque, time per cycle) and the learning curve",
    )
    reproduce.add_arguments(p)
    p.set_defaults(func=reproduce.main)
    p = sub.add_parser("compare", help="agents x filters x scenarios x seeds comparison table")
    compare.add_arguments(p)
    p.set_defaults(func=compare.main)
    p = sub.add_parser(
        "robustness",
        help="filters x perturbed plants and sensors x nominals: violations on the true position",
    )
    robustness.add_arguments(p)
    p.set_defaults(func=robustness.main)
    p = sub.add_parser(
        "ablation",
        help="which ingredient of the filter keeps the joint inside: barrier order, α_1, "
        "look-ahead, data model, on the Panda",
    )
    ablation.add_arguments(p)
    p.set_defaults(func=ablation.main)
    p = sub.add_parser(
        "robot",
        help="filtered ILC iterations on a Franka via franky (--sim: franky-sim on 127.0.0.1)",
    )
    robot.add_arguments(p)
    p.set_defaults(func=robot.main)
    p = sub.add_parser(
        "report",
        help="rewrite the rendered results from docs/benchmarks (--check: only compare)",
    )
    report.add_arguments(p)
    p.set_defaults(func=report.main)
    p = sub.add_parser(
        "list", help="the scenarios, the named agents and filters, and whether each can run"
    )
    p.set_defaults(func=_list)
    return parser


def _user_errors() -> tuple[type[BaseException], ...]:
    """The packages' errors that mean "what you asked for cannot be", not "a bug": an unknown
    or unavailable component, an option the env, the filter or an agent refuses."""
    # imported here, not at the top: agents.errors imports every agent
    from agents.errors import (
        ComponentUnavailableError,
        IncompatibleComponentError,
        InvalidAgentConfigError,
        UnknownComponentError,
    )
    from panda_ilc_env.errors import InvalidOptionError, InvalidTaskError, RobotUnavailableError
    from safety_filter.errors import ConfigurationError

    return (
        SweepError,
        ReportError,
        UnknownComponentError,
        ComponentUnavailableError,
        IncompatibleComponentError,
        InvalidAgentConfigError,
        InvalidOptionError,
        InvalidTaskError,
        RobotUnavailableError,
        ConfigurationError,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``panda-ilc`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-") and argv[0] not in COMMANDS:
        return fail("panda-ilc", unknown_name_message("command", argv[0], COMMANDS))
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or the one-line error already printed (2)
        return int(exc.code or 0)
    args.argv = argv
    try:
        status: int = args.func(args)
    except _user_errors() as exc:
        return fail(f"panda-ilc {args.command}", str(exc))
    except SystemExit as exc:  # a verb's own refusal, SystemExit("message"): one line too
        if isinstance(exc.code, str):
            return fail(f"panda-ilc {args.command}", exc.code)
        raise
    except KeyboardInterrupt:
        # Every finished cell is already on disk: say so instead of printing a traceback.
        print(
            "\ninterrupted: finished cells are kept; rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    return status


if __name__ == "__main__":
    sys.exit(main())

"""scripts.provenance.script_arguments: the same recorded command through panda-ilc and
through ``python -m scripts.X``."""

from __future__ import annotations

import argparse

from scripts.provenance import script_arguments


def test_the_subcommand_panda_ilc_puts_first_is_not_an_argument() -> None:
    via_cli = argparse.Namespace(argv=["robustness", "--jobs", "2"])
    via_module = argparse.Namespace(argv=["--jobs", "2"])
    assert script_arguments(via_cli, "robustness") == ["--jobs", "2"]
    assert script_arguments(via_module, "robustness") == ["--jobs", "2"]


def test_only_the_own_subcommand_is_dropped_and_missing_argv_is_empty() -> None:
    assert script_arguments(argparse.Namespace(argv=["ablation", "x"]), "robot") == [
        "ablation",
        "x",
    ]
    assert script_arguments(argparse.Namespace(), "robot") == []
    assert script_arguments(argparse.Namespace(argv=None), "robot") == []

"""Every ``panda-ilc`` verb: a mistake in what the user typed is one line on stderr, exit status
2, no traceback; an unknown name gets the closest valid one and the list of valid ones."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from scripts import ablation, robustness
from scripts.cli import COMMANDS, main

REPO = Path(__file__).resolve().parent.parent

# (argv, the closest name the message must offer, a valid name it must list)
TYPOS = [
    (["demp"], "demo", "compare"),
    (["demo", "--scenario", "papr"], "paper", "two_sided"),
    (["demo", "--agent", "mfipx"], "mfipc", "pd"),
    (["demo", "--filter", "none", "dhicbf"], "dhi-cbf", "il-cbf"),
    (["demo", "--noise", "realistc"], "realistic", "none"),
    # the newcomer's typo of issue: a traceback ending in InvalidTaskError before
    (
        ["compare", "--agents", "mfipc", "--filters", "none", "--scenarios", "papr"],
        "paper",
        "paper",
    ),
    (["compare", "--agents", "mfipx"], "mfipc", "ilc"),
    (["compare", "--filters", "dhi_cbf"], "dhi-cbf", "oracle"),
    (["compare", "--noise", "realistc"], "realistic", "none"),
    (["compare", "--timing", "iteratoin"], "iteration", "steps"),
    (["reproduce", "--scenario", "papr"], "paper", "seven_joints"),
    (["reproduce", "--roles", "projct"], "project", "oracle"),
    (["reproduce", "--method", "project=mfipcc/dhi-cbf"], "mfipc", "ilc"),
    (["reproduce", "--method", "project=mfipc/dhi-cfb"], "dhi-cbf", "none"),
    (["robustness", "--filters", "defualt"], "default", "paper_time"),
    (["robustness", "--perturbations", "fast_bond"], "fast_bound", "nominal"),
    (["robustness", "--nominals", "pussh"], "push", "learning"),
    (["ablation", "--rows", "o2_brakng"], "o2_braking", "paper_time"),
    (["ablation", "--scenarios", "fast_bund"], "fast_bound", "delay_3"),
    (["ablation", "--nominals", "bnag"], "bang", "mfipc"),
    (["robot", "--sim", "--scenario", "papr"], "paper", "two_sided"),
    (["robot", "--sim", "--agent", "mfpic"], "mfipc", "pd"),
]


@pytest.mark.parametrize(("argv", "closest", "listed"), TYPOS, ids=[" ".join(t[0]) for t in TYPOS])
def test_a_typo_in_a_name_is_one_line_with_the_closest_and_the_valid_names(
    argv: list[str], closest: str, listed: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    (line,) = lines
    assert line.startswith("panda-ilc")
    assert f"did you mean '{closest}'?" in line
    assert listed in line.split("valid:", 1)[1]
    assert "Traceback" not in captured.err + captured.out


def test_every_verb_is_covered_by_a_typo() -> None:
    covered = {argv[0] for argv, _, _ in TYPOS if argv[0] in COMMANDS}
    # report and list take no names: their mistakes are unknown options (below)
    assert covered | {"report", "list"} == set(COMMANDS)


@pytest.mark.parametrize(
    "argv",
    [
        ["report", "--chek"],
        ["list", "agents"],
        ["demo", "--iterations", "ten"],
        ["demo", "--filter"],
        # (the preset's 50 iterations ran here before: 0 was read as "not given")
        ["compare", "--iterations", "0", "--agents", "zero", "--filters", "none", "--quick"],
        ["demo", "--iterations", "0"],
        [],
    ],
    ids=lambda a: " ".join(a) or "(nothing)",
)
def test_other_mistakes_are_one_line_and_exit_2(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert len(captured.err.strip().splitlines()) == 1, captured.err
    assert "Traceback" not in captured.err + captured.out


@pytest.mark.parametrize(
    ("argv", "slug"),
    [
        (["ablation", "--scenarios", "fast bound"], "fast_bound"),
        (["ablation", "--scenarios", "noise 1e-4"], "noise_1e-4"),
        (["robustness", "--perturbations", "fast bound 0.1+0.05 sin 4πt"], "fast_bound"),
        (["robustness", "--perturbations", "friction 1 N·m"], "friction_1"),
    ],
)
def test_a_former_cell_name_is_refused_with_its_slug(
    argv: list[str], slug: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"is now called '{slug}'" in err and len(err.strip().splitlines()) == 1


def test_cell_and_scenario_names_are_slugs_usable_unquoted() -> None:
    import panda_ilc_env

    names = [
        *ablation.SCENARIOS, *ablation.ROWS, *ablation.NOMINALS,
        *(p.name for p in robustness.PERTURBATIONS), *robustness.MUJOCO_CASES,
        *robustness.FILTERS, *robustness.NOMINALS, *panda_ilc_env.SCENARIOS,
    ]  # fmt: skip
    for name in names:
        assert name.isascii() and name.replace("_", "").replace("-", "").replace(".", "")
        assert all(c.isalnum() or c in "_-." for c in name), name


def test_the_committed_result_files_render_the_same_with_the_slugs() -> None:
    """Files written before the slugs hold the former names; the tables read both alike."""
    abl = [dict(r) for r in csv.DictReader((REPO / "docs/benchmarks/ablation/ablation.csv").open())]
    renamed = [{**r, "scenario": ablation.scenario_of(r["scenario"]).name} for r in abl]
    assert {r["scenario"] for r in renamed} <= set(ablation.SCENARIOS)
    assert ablation.scenario_table(renamed) == ablation.scenario_table(abl)
    assert ablation.summary_table(renamed) == ablation.summary_table(abl)
    path = REPO / "docs/benchmarks/robustness/robustness.csv"
    rob = [dict(r) for r in csv.DictReader(path.open())]
    former = {**robustness.RENAMED_PERTURBATIONS, **robustness.RENAMED_CASES}
    slugged = [{**r, "perturbation": former.get(r["perturbation"], r["perturbation"])} for r in rob]
    names = {p.name for p in robustness.PERTURBATIONS} | set(robustness.MUJOCO_CASES)
    assert {r["perturbation"] for r in slugged} <= names
    assert robustness.summary_table(slugged) == robustness.summary_table(rob)
    # the summary the pages quote reads a slug and its former name alike
    from scripts.tables import read_csv

    rows = [{**r, "seed": r.get("seed", 0)} for r in read_csv(path)]
    meta = {"wall_s": 1.0, "seeds": {"development": 0, "held_out": None}}
    again = [{**r, "perturbation": former.get(r["perturbation"], r["perturbation"])} for r in rows]
    s_old = robustness.summarise(rows, meta)["summary"]["noise4"]
    assert s_old == robustness.summarise(again, meta)["summary"]["noise4"]
    assert s_old["mfipc"]["default"] is not None

"""``panda-ilc report``: the README's results section is what the committed result files say."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from scripts import report, report_facts
from scripts.cli import main
from scripts.errors import DirtyResultError, ReportError

ROOT = report.REPO_ROOT


def _copy(tmp_path: Path) -> Path:
    """README, the pages of docs/, the templates and every result file the registry reads, in a
    fresh tree."""
    shutil.copy(ROOT / "README.md", tmp_path / "README.md")
    files: set[str] = {str(p.relative_to(ROOT)) for p in report.pages(ROOT)}
    files |= {str(p.relative_to(ROOT)) for p in report.templates(ROOT).values()}
    for s in report_facts.SOURCES.values():
        files.update(p for p in (s.path, s.provenance) if p)
        if s.commits is not None:
            files.update(str(p.relative_to(ROOT)) for p in ROOT.glob(s.commits[0]))
    for rel in files:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    return tmp_path


def test_readme_results_match_the_committed_result_files(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # The CI check: every result file the README uses was made from a clean commit.
    assert main(["report", "--check"]) == 0, capsys.readouterr().err
    mismatches, rendered = report.check(ROOT, allow_dirty=False)
    assert mismatches == []
    assert len(rendered.facts) > 100


def test_the_templates_use_every_table_and_only_registered_facts() -> None:
    used: set[str] = set()
    for path in report.templates(ROOT).values():
        found = set(re.findall(r"\{\{\s*([^{}]+?)\s*\}\}", path.read_text()))
        facts = {u for u in found if ":" not in u}
        assert facts <= set(report_facts.FACTS), (path, facts - set(report_facts.FACTS))
        used |= found
    assert {f"table:{t}" for t in report_facts.TABLES} <= used


def test_every_template_is_rendered_in_exactly_one_place() -> None:
    # one figure per quantity, in one place: a template fills one block of one page
    places: dict[str, list[str]] = {}
    for page in report.pages(ROOT):
        rel = page.relative_to(ROOT).as_posix()
        for block in report.blocks(page.read_text(), rel):
            places.setdefault(block.name, []).append(rel)
    assert {n: len(p) for n, p in places.items()} == {n: 1 for n in report.templates(ROOT)}
    assert places["results"] == ["README.md"]
    assert len(places) > 1  # docs/ has blocks of its own


def test_a_hand_edited_number_in_a_docs_block_fails_the_check_naming_file_and_fact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy(tmp_path)
    page = root / "docs/method_mfipc.md"
    text = page.read_text()
    rendered = report.render(report.templates(root)["mfipc_measured"].read_text(), root=root)
    shown = next(f for f in rendered.facts if f[1] == "doc.mfipc.mfipc-paper.rises")[2]
    row = next(line for line in text.splitlines() if line.startswith("| MFIPC paper |"))
    cells = row.split(" | ")
    cells[7] = "99"  # the rises column
    assert row.split(" | ")[7] == shown
    edited = text.replace(row, " | ".join(cells), 1)
    assert edited != text
    page.write_text(edited)
    status = main(["report", "--check", "--root", str(root)])
    err = capsys.readouterr().err
    assert status == 1
    line = text[: text.index(row)].count("\n") + 1
    assert (
        f"docs/method_mfipc.md: block 'mfipc_measured' line {line}: fact "
        f"'doc.mfipc.mfipc-paper.rises' is {shown} in "
        "docs/benchmarks/filter/mfipc_50_variants/bench_mfipc_curves.csv but "
        "docs/method_mfipc.md says 99"
    ) in err
    mismatches, _ = report.check(root)
    assert {(m.file, m.block) for m in mismatches} == {("docs/method_mfipc.md", "mfipc_measured")}
    # panda-ilc report rewrites it back, and the check passes again
    assert main(["report", "--root", str(root)]) == 0
    assert page.read_text() == text
    assert main(["report", "--check", "--root", str(root)]) == 0


def test_an_unknown_block_name_is_an_error_listing_the_templates(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    page = root / "docs/method_env.md"
    page.write_text(
        page.read_text()
        + "\n<!-- report:begin no_such_block -->\n<!-- report:end no_such_block -->\n"
    )
    names = sorted(report.templates(root))
    with pytest.raises(ReportError) as info:
        report.check(root)
    message = str(info.value)
    assert "docs/method_env.md" in message and "unknown block 'no_such_block'" in message
    assert ", ".join(names) in message
    with pytest.raises(ReportError, match="no_such_block"):
        report.write(root)
    assert main(["report", "--check", "--root", str(root)]) == 2


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("<!-- report:begin a -->\n", "block 'a' has no end marker"),
        ("<!-- report:end a -->\n", "without its begin marker"),
        ("<!-- report:begin a -->\n<!-- report:end b -->\n", "without its begin marker"),
        (
            "<!-- report:begin a -->\n<!-- report:begin b -->\n<!-- report:end b -->\n",
            "block 'b' begins inside block 'a'",
        ),
    ],
)
def test_unpaired_block_markers_are_errors(text: str, error: str) -> None:
    with pytest.raises(ReportError, match=error):
        report.blocks("x\n" + text, "docs/page.md")


def test_a_marker_quoted_inside_a_line_is_text() -> None:
    assert report.blocks("write `<!-- report:begin NAME -->` on a line of its own\n", "d.md") == []


def test_a_hand_edited_number_fails_the_check_naming_file_and_fact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy(tmp_path)
    readme = root / "README.md"
    text = readme.read_text()
    value = report.render(
        (root / "docs/templates/results.md").read_text(), root=root, allow_dirty=True
    )
    shown = next(f for f in value.facts if f[1] == "cost.paper.ratio")[2]
    edited = text.replace(f"**{shown}×** for one joint", "**9.99×** for one joint", 1)
    assert edited != text
    readme.write_text(edited)
    status = main(["report", "--check", "--allow-dirty", "--root", str(root)])
    err = capsys.readouterr().err
    assert status == 1
    assert "fact 'cost.paper.ratio'" in err
    assert f"is {shown} in docs/benchmarks/filter/cost/bench_filter_cost.csv" in err
    assert "the README says 9.99" in err
    # panda-ilc report rewrites it back, and the check passes again
    assert main(["report", "--allow-dirty", "--root", str(root)]) == 0
    assert readme.read_text() == text
    assert main(["report", "--check", "--allow-dirty", "--root", str(root)]) == 0


def test_a_changed_result_file_fails_the_check_until_re_rendered(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    fuzz = root / "docs/benchmarks/robustness/fuzz.json"
    data = json.loads(fuzz.read_text())
    shown = str(data["failures"])
    data["failures"] = data["failures"] + 7
    fuzz.write_text(json.dumps(data))
    changed = str(data["failures"])
    mismatches, _ = report.check(root, allow_dirty=True)
    assert [f[:3] for m in mismatches for f in m.facts] == [("fuzz.failures", changed, shown)]
    report.write(root, allow_dirty=True)
    assert (
        f"**{changed}\n  of" in (root / "README.md").read_text()
        or f"**{changed} of" in (root / "README.md").read_text()
    )
    assert report.check(root, allow_dirty=True)[0] == []


def test_a_dirty_result_file_is_refused_without_allow_dirty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy(tmp_path)
    cost = root / "docs/benchmarks/filter/cost/meta.json"
    meta = json.loads(cost.read_text())
    assert meta["clean_tree"] is True
    meta["clean_tree"] = False
    cost.write_text(json.dumps(meta))
    template = (root / "docs/templates/results.md").read_text()
    with pytest.raises(DirtyResultError) as info:
        report.render(template, root=root)
    assert "docs/benchmarks/filter/cost/meta.json" in info.value.files
    assert main(["report", "--check", "--root", str(root)]) == 2
    assert "docs/benchmarks/filter/cost/meta.json" in capsys.readouterr().err
    rendered = report.render(template, root=root, allow_dirty=True)
    assert "**uncommitted changes in the tree**" in rendered.text


def test_provenance_reads_the_flags_the_scripts_write(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text(json.dumps({"command": "x", "code": "abc1234+dirty"}))
    (tmp_path / "b.json").write_text(json.dumps({"git_commit": "abc", "tree_clean": True}))
    a = report.read_provenance(tmp_path, report.Source("a", "a.json"))
    b = report.read_provenance(tmp_path, report.Source("b", "b.json"))
    assert a.clean_tree is False and "clean_tree" in a.missing and "machine" in a.missing
    assert b.clean_tree is True and b.commit == "abc" and "command" in b.missing


def test_selectors_aggregate_and_fail_loudly(tmp_path: Path) -> None:
    (tmp_path / "r.csv").write_text("a,b\n1,2.0\n1,3.0\n2,5.0\n")
    sources = {"s": report.Source("s", "r.csv")}

    def fact(agg: str) -> dict[str, report.Fact]:
        return {"x": report.Fact("x", "s", ({"a": 1}, "b"), report_facts.sig(2), agg)}

    def run(agg: str) -> str:
        return report.render("{{x}}", root=tmp_path, facts=fact(agg), sources=sources,
                             tables={}).text  # fmt: skip

    assert [run(a) for a in ("sum", "max", "range", "count")] == ["5.0", "3.0", "2.0–3.0", "2.0"]
    with pytest.raises(ReportError, match="matches 2 values, not one"):
        run("one")
    with pytest.raises(ReportError, match="unknown fact"):
        report.render("{{nope}}", root=tmp_path, facts={}, sources=sources, tables={})


def test_the_readme_needs_exactly_one_results_region(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    readme = root / "README.md"
    readme.write_text(readme.read_text().replace(report.MARK_END, ""))
    with pytest.raises(ReportError, match="results:start"):
        report.check(root, allow_dirty=True)


def test_a_run_with_failed_cells_is_not_rendered(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    run = root / "docs/benchmarks/compare/paper_20/run.json"
    data = json.loads(run.read_text())
    data["errors"] = [{"agent": "mfipc", "message": "boom"}]
    run.write_text(json.dumps(data))
    with pytest.raises(ReportError, match="1 failed cell"):
        report.check(root, allow_dirty=True)


def test_the_estimator_verdict_and_ranges_follow_the_rows() -> None:
    from scripts.report_facts import _converges, _estimator_matters, _rel_range

    def rows(frozen_factor: float) -> list[dict[str, object]]:
        out: list[dict[str, object]] = []
        for i in range(3):
            for agent, v in (("mfipc", 1.0), ("mfipc-frozen", frozen_factor), ("ilc", 0.5)):
                out.append({"noise": "none", "scenario": "paper", "agent": agent, "iteration": i,
                            "rmse_outside_conflict": v * 1e-3 / (i + 1)})  # fmt: skip
        return out

    assert _estimator_matters(rows(1.01)) == "fails"  # 1 % worse frozen: not a contribution
    assert _estimator_matters(rows(1.05)) == "holds"
    assert _rel_range("mfipc", "ilc")(rows(1.0)) == "+100 % to +100 %"
    assert _rel_range("mfipc-frozen", "mfipc")(rows(1.05)) == "+5 % to +5 %"
    curve: list[dict[str, float]] = [
        {"iteration": i, "rmse_outside_conflict": 1.0 / (i + 1)} for i in range(8)
    ]
    assert _converges(curve) == "holds"
    curve[6]["rmse_outside_conflict"] = 1.0  # a rise after iteration 5
    assert _converges(curve) == "fails"

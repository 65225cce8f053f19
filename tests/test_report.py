"""``panda-ilc report``: the README and docs/ say what the committed result files say, and a
result whose code has changed since it ran is listed and marked."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from scripts import report
from scripts.cli import main
from scripts.errors import DirtyResultError, ReportError
from scripts.provenance import blob_hash

ROOT = report.REPO_ROOT


def _copy(tmp_path: Path, *, code: bool = True) -> Path:
    """README, the pages of docs/, the templates, every result file and every file their
    fingerprints name (so what is stale is what is stale in the tree) in a fresh tree."""
    shutil.copy(ROOT / "README.md", tmp_path / "README.md")
    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    if code:
        for r in report.results(ROOT).values():
            for rel in r.doc["fingerprint"]["files"]:
                if (ROOT / rel).is_file() and not (tmp_path / rel).exists():
                    (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy(ROOT / rel, tmp_path / rel)
    return tmp_path


def _result(root: Path, name: str) -> tuple[Path, dict[str, object]]:
    r = report.results(root)[name]
    return root / r.path, json.loads((root / r.path).read_text())


def test_the_pages_match_the_committed_result_files(capsys: pytest.CaptureFixture[str]) -> None:
    # The CI check: every block as rendered, every result file clean, every value rendered.
    assert main(["report", "--check"]) == 0, capsys.readouterr().err
    mismatches, rendered = report.check(ROOT, allow_dirty=False)
    assert mismatches == [] and report.unused(ROOT, rendered) == []
    assert len(rendered.facts) > 100


def test_every_template_is_rendered_in_exactly_one_place() -> None:
    places: dict[str, list[str]] = {}
    for page in report.pages(ROOT):
        rel = page.relative_to(ROOT).as_posix()
        for block in report.blocks(page.read_text(), rel):
            places.setdefault(block.name, []).append(rel)
    assert {n: len(p) for n, p in places.items()} == {n: 1 for n in report.templates(ROOT)}
    assert places["headline"] == ["README.md"] and places["results"] == ["docs/results.md"]


def test_a_hand_edited_number_fails_the_check_naming_file_and_value(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy(tmp_path)
    page = root / "docs/results.md"
    text = page.read_text()
    rendered = report.render(report.templates(root)["results"].read_text(), root=root,
                             allow_dirty=True)  # fmt: skip
    shown = next(f for f in rendered.facts if f[1] == "cost.paper.ratio:fix2")[2]
    edited = text.replace(f"**{shown}", "**9.99", 1)
    assert edited != text
    page.write_text(edited)
    status = main(["report", "--check", "--allow-dirty", "--root", str(root)])
    err = capsys.readouterr().err
    assert status == 1
    assert (
        f"{{{{cost.paper.ratio:fix2}}}} is {shown} in "
        "docs/benchmarks/filter/cost/bench_filter.json but docs/results.md says 9.99"
    ) in err
    # panda-ilc report rewrites it back, and the check passes again
    assert main(["report", "--allow-dirty", "--root", str(root)]) == 0
    assert page.read_text() == text
    assert main(["report", "--check", "--allow-dirty", "--root", str(root)]) == 0


def test_a_changed_result_file_fails_the_check_until_re_rendered(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    path, data = _result(root, "fuzz")
    held = data["summary"]["held_out"]  # type: ignore[index]
    shown = str(held["failures"])
    held["failures"] += 7
    path.write_text(json.dumps(data))
    changed = str(held["failures"])
    mismatches, _ = report.check(root, allow_dirty=True)
    assert {f[:3] for m in mismatches for f in m.facts} == {
        ("fuzz.held_out.failures", changed, shown)
    }
    report.write(root, allow_dirty=True)
    assert report.check(root, allow_dirty=True)[0] == []


def test_a_value_that_no_page_renders_fails_the_check(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy(tmp_path, code=True)
    path, data = _result(root, "cost")
    data["summary"]["spare"] = 1.0  # type: ignore[index]
    path.write_text(json.dumps(data))
    assert main(["report", "--check", "--allow-dirty", "--root", str(root)]) == 1
    assert "rendered nowhere: docs/benchmarks/filter/cost/bench_filter.json: spare" in (
        capsys.readouterr().err
    )


def _fresh(root: Path, name: str) -> None:
    """Make the result file ``name`` under ``root`` match the tree (as a re-run would)."""
    path, data = _result(root, name)
    fp = data["fingerprint"]  # type: ignore[index]
    fp["files"] = {rel: blob_hash((root / rel).read_bytes()) for rel in fp["files"]
                   if (root / rel).is_file()}  # fmt: skip
    path.write_text(json.dumps(data))


def test_a_change_to_the_filter_stales_the_filter_results_and_marks_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy(tmp_path, code=True)
    for name in ("cost", "env_paper"):
        _fresh(root, name)
    # the negative control: a result whose code is the env's alone (the env step imports
    # safety_filter's constraints for the task-space scenarios, so the real file's fingerprint
    # holds the filter's modules too; here they are left out, as for a result that never ran them)
    path, data = _result(root, "env_paper")
    files = data["fingerprint"]["files"]  # type: ignore[index]
    for rel in [r for r in files if r.startswith("safety_filter/")]:
        del files[rel]
    path.write_text(json.dumps(data))
    found = report.results(root)
    assert not found["cost"].stale and not found["env_paper"].stale
    core = root / "safety_filter/core.py"
    core.write_text(core.read_text() + "\n# a change\n")
    found = report.results(root)
    # the filter's cost ran the filter's step; the env's step did not
    assert found["cost"].changed == ["safety_filter/core.py"]
    assert not found["env_paper"].stale
    assert main(["report", "--stale", "--root", str(root)]) == 1
    out = capsys.readouterr().out
    assert "docs/benchmarks/filter/cost/bench_filter.json (cost): 1 changed: " in out
    assert "re-run: python -m scripts.bench_filter" in out
    assert "docs/benchmarks/env/paper.json" not in out
    rendered = report.render("{{cost.paper.ratio:fix2}} {{source:cost}}", root=root,
                             allow_dirty=True)  # fmt: skip
    assert rendered.text.split()[0].endswith(report.STALE_MARK)
    assert f"**{report.STALE_MARK} stale**" in rendered.text
    assert "read from a result file whose code has changed" in rendered.text
    fresh = report.render("{{env_paper.bare.us:sig2}}", root=root, allow_dirty=True)
    assert report.STALE_MARK not in fresh.text


def test_a_dirty_result_file_is_refused_without_allow_dirty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy(tmp_path)
    path, data = _result(root, "cost")
    data["provenance"]["clean_tree"] = False  # type: ignore[index]
    path.write_text(json.dumps(data))
    with pytest.raises(DirtyResultError) as info:
        report.render("{{cost.paper.ratio:fix2}}", root=root)
    assert info.value.files == ["docs/benchmarks/filter/cost/bench_filter.json"]
    assert main(["report", "--check", "--root", str(root)]) == 2
    assert "docs/benchmarks/filter/cost/bench_filter.json" in capsys.readouterr().err
    text = report.render("{{source:cost}}", root=root, allow_dirty=True).text
    assert "**uncommitted changes in the tree**" in text


@pytest.mark.parametrize(
    ("value", "fmt", "text"),
    [
        (2.4e-4, "sci2", "2.4e-4"),
        (0.00023627, "sig2", "0.00024"),
        (1.6525, "fix2", "1.65"),
        (0.1847, "pct0", "18 %"),
        (62177, None, "62,177"),
        (-93749.9, "int", "-93,750"),
        (0.0, "sci2", "0"),
        (None, None, "n/a"),
        ("holds", None, "holds"),
    ],
)
def test_values_are_formatted_as_the_template_asks(
    value: object, fmt: str | None, text: str
) -> None:
    assert report.format_value(value, fmt) == text


def test_bad_placeholders_and_formats_are_errors(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    with pytest.raises(ReportError, match="no result file is named 'nope'"):
        report.render("{{nope.x}}", root=root, allow_dirty=True)
    with pytest.raises(ReportError, match=r"has no value 'paper\.nope'"):
        report.render("{{cost.paper.nope}}", root=root, allow_dirty=True)
    with pytest.raises(ReportError, match="unknown format 'sci'"):
        report.render("{{cost.paper.ratio:sci}}", root=root, allow_dirty=True)
    with pytest.raises(ReportError, match="has no table 'nope'"):
        report.render("{{table:cost.nope}}", root=root, allow_dirty=True)


def test_an_unknown_block_name_is_an_error_listing_the_templates(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    page = root / "docs/method_env.md"
    page.write_text(
        page.read_text()
        + "\n<!-- report:begin no_such_block -->\n<!-- report:end no_such_block -->\n"
    )
    with pytest.raises(ReportError) as info:
        report.check(root, allow_dirty=True)
    message = str(info.value)
    assert "docs/method_env.md" in message and "unknown block 'no_such_block'" in message
    assert ", ".join(sorted(report.templates(root))) in message
    assert main(["report", "--check", "--allow-dirty", "--root", str(root)]) == 2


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


def test_the_readme_needs_exactly_one_results_region(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    readme = root / "README.md"
    readme.write_text(readme.read_text().replace(report.MARK_END, ""))
    with pytest.raises(ReportError, match="results:start"):
        report.check(root, allow_dirty=True)


def test_a_run_with_failed_cells_is_not_rendered(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    path, data = _result(root, "compare")
    data["errors"] = [{"agent": "mfipc", "message": "boom"}]
    path.write_text(json.dumps(data))
    with pytest.raises(ReportError, match="1 failed cell"):
        report.check(root, allow_dirty=True)


def test_two_result_files_of_one_name_are_an_error(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    path, _ = _result(root, "cost")
    shutil.copy(path, path.with_name("again.json"))
    with pytest.raises(ReportError, match="two result files are named 'cost'"):
        report.results(root)

"""scripts.provenance: the recorded command, the fingerprint of what a run exercised, the
clean-tree flag, the held-out seed; scripts.sweep.prune."""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import pytest

from scripts.provenance import (
    changed_files,
    fingerprint,
    held_out_seed,
    import_closure,
    script_arguments,
)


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


def test_the_closure_follows_lazy_imports_and_registry_names_but_not_main_blocks(
    tmp_path: Path,
) -> None:
    pkg = tmp_path / "scripts"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text(
        "def f():\n    from scripts import b\n    return _attr('scripts.c', 'X')\n"
        "if __name__ == '__main__':\n    import scripts.d\n"
    )
    for name in ("b", "c", "d"):
        (pkg / f"{name}.py").write_text("import numpy\n")
    assert import_closure(["scripts.a"], tmp_path) == [
        "scripts/__init__.py", "scripts/a.py", "scripts/b.py", "scripts/c.py"
    ]  # fmt: skip


def test_the_fingerprint_is_git_blob_hashes_and_a_change_is_found(tmp_path: Path) -> None:
    pkg = tmp_path / "agents"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from agents import x\n")
    (pkg / "x.py").write_text("X = 1\n")
    (pkg / "model.xml").write_text("<mujoco/>\n")
    fp = fingerprint(["agents"], root=tmp_path)
    assert set(fp["files"]) == {"agents/__init__.py", "agents/x.py", "agents/model.xml"}
    out = subprocess.run(["git", "hash-object", str(pkg / "x.py")], capture_output=True,
                         text=True, check=True).stdout.strip()  # fmt: skip
    assert fp["files"]["agents/x.py"] == out
    assert changed_files(fp["files"], tmp_path) == []
    (pkg / "x.py").write_text("X = 2\n")
    assert changed_files(fp["files"], tmp_path) == ["agents/x.py"]


def _repo(tmp_path: Path) -> Path:
    def git(*a: str) -> None:
        subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "agents").mkdir()
    (tmp_path / "agents" / "a.py").write_text("A = 1\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    return tmp_path


def test_a_new_untracked_module_makes_the_tree_dirty_and_a_docs_change_does_not(
    tmp_path: Path,
) -> None:
    from scripts.provenance import _clean

    root = _repo(tmp_path)
    assert _clean(root)
    (root / "README.md").write_text("a result was written\n")
    assert _clean(root)  # results and pages do not shape a number
    (root / "agents" / "new.py").write_text("B = 2\n")
    assert not _clean(root)


def test_the_held_out_seed_comes_from_the_commit() -> None:
    assert held_out_seed({"commit": "00000010ffff"}) == 16
    with pytest.raises(ValueError, match="no commit"):
        held_out_seed({"commit": "unknown"})


def test_prune_deletes_the_cells_of_other_code_with_their_arrays(tmp_path: Path) -> None:
    from scripts.sweep import prune, write_cell

    old = write_cell(tmp_path, {"agent": "a", "code": "old"}, {"_arrays": {"x": [1.0]}})
    new = write_cell(tmp_path, {"agent": "a", "code": "new"}, {})
    assert old.with_suffix(".npz").is_file()
    assert prune(tmp_path, lambda c: c.get("code") == "new") == [old]
    assert not old.exists() and not old.with_suffix(".npz").exists() and new.exists()


def test_a_result_computed_from_runs_inherits_their_fingerprints(tmp_path: Path) -> None:
    from scripts.provenance import provenance, write_result

    out = tmp_path / "r.json"
    runs = [{"agents/x.py": "a" * 40}, {"agents/x.py": "b" * 40, "agents/y.py": "c" * 40}]
    doc = write_result(out, "r", prov=provenance(["x"]), module="scripts.tables",
                       summary={"v": 1}, upstream=runs)  # fmt: skip
    assert out.is_file() and json.loads(out.read_text())["name"] == "r"
    files = doc["fingerprint"]["files"]
    assert files["agents/x.py"] == "mixed" and files["agents/y.py"] == "c" * 40
    assert "scripts/tables.py" in files

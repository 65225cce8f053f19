"""The README's two set-up commands, timed on a fresh clone: what a new user and CI see.

    python -m scripts.fresh_install --out docs/benchmarks/setup/fresh_install.json
    python -m scripts.fresh_install --no-tests      # the main job only (about a minute)

The clone is of the committed tree (``git clone`` of this checkout's HEAD into a temporary
folder: uncommitted changes are not in it, as on CI). In it, as the README says:

1. **the main job**: ``python -m venv .venv && .venv/bin/pip install -e ".[plot]"``, then
   ``.venv/bin/panda-ilc demo`` (MFIPC without and behind the filter; no torch);
2. **the tests** (``--tests``, the default): ``.ci/run`` itself, which creates its own venv
   (``torch==2.13.0`` first, then ``.[dev,robot,fast]``) and runs the README's pytest command.

Each step's wall time, the venvs' sizes on disk and pytest's count of passed and failed tests
go to the result file; the exit status is 1 when a step fails. Times depend on the machine's
load and on the package index (a local mirror here): the file records the machine and the load
average at the start.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "run_step"]

REPO_ROOT = Path(__file__).resolve().parents[1]

CI_LIMIT_S = 5400.0
"""CI's limit for ``.ci/run`` on a clean clone (s)."""


def run_step(cmd: str, cwd: Path, log: Path) -> tuple[float, int, str]:
    """Run ``cmd`` in a shell in ``cwd``; (wall s, exit status, its output) with the output
    also appended to ``log``."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        cmd, shell=True, cwd=cwd, capture_output=True, text=True, env=_clean_env(), check=False
    )
    wall = time.perf_counter() - t0
    out = proc.stdout + proc.stderr
    with log.open("a") as f:
        f.write(f"$ {cmd}\n{out}\n[exit {proc.returncode}, {wall:.1f} s]\n")
    return wall, proc.returncode, out


def _clean_env() -> dict[str, str]:
    """This process's environment without what would let the clone see this checkout (its
    PYTHONPATH, an active venv) or a warm compile cache."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.pop("NUMBA_CACHE_DIR", None)
    return env


def _size_mb(path: Path) -> float:
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            p = Path(root) / name
            if not p.is_symlink():
                total += p.stat().st_size
    return total / 1e6


def _pytest_counts(out: str) -> dict[str, Any]:
    """pytest's last summary line: passed, failed, errors and its own seconds."""
    line = ""
    for candidate in out.splitlines():
        if re.search(r"\d+ (passed|failed)", candidate) and " in " in candidate:
            line = candidate
    counts: dict[str, Any] = {"line": line.strip("= ")}
    for word in ("passed", "failed", "error", "errors", "skipped"):
        m = re.search(rf"(\d+) {word}\b", line)
        if m:
            counts["errors" if word == "error" else word] = int(m.group(1))
    m = re.search(r" in ([\d.]+)s", line)
    counts["pytest_s"] = float(m.group(1)) if m else None
    return counts


def main(argv: list[str] | None = None) -> int:
    """Clone, install, run; write the result file. Returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("results/fresh_install.json"))
    p.add_argument("--tests", action=argparse.BooleanOptionalAction, default=True,
                   help="also run .ci/run in the clone (about 10 minutes)")  # fmt: skip
    p.add_argument("--keep", action="store_true", help="keep the clone (its path is printed)")
    args = p.parse_args(argv)
    from scripts.provenance import provenance, verdict, write_result

    used = list(argv) if argv is not None else sys.argv[1:]
    prov = provenance(["python", "-m", "scripts.fresh_install", *used])
    load = os.getloadavg()[0]
    work = Path(tempfile.mkdtemp(prefix="panda_ilc_fresh_"))
    log = args.out.with_suffix(".log")
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_text("")
    clone = work / "panda-ilc"
    summary: dict[str, Any] = {"load_at_start": round(load, 2)}
    details: dict[str, Any] = {}
    status = 0
    try:
        wall, rc, _ = run_step(f"git clone -q {REPO_ROOT} {clone}", work, log)
        if rc != 0:
            print(f"git clone failed (see {log})", file=sys.stderr)
            return 1
        py = sys.executable
        # the README's commands as written (the interpreter running this script as `python`)
        install = f'{py} -m venv .venv && .venv/bin/pip install -e ".[plot]"'
        wall, rc, _ = run_step(install, clone, log)
        summary["install"] = {"s": round(wall, 1), "venv_mb": round(_size_mb(clone / ".venv"))}
        details["install_ok"] = rc == 0
        print(f"main job install: {wall:.0f} s, rc {rc}, {summary['install']['venv_mb']} MB")
        if rc == 0:
            demo = ".venv/bin/panda-ilc demo"
            wall, rc, out = run_step(demo, clone, log)
            summary["demo_s"] = round(wall, 1)
            details["demo_ok"] = rc == 0
            print(f"panda-ilc demo: {wall:.0f} s, rc {rc}")
        status |= int(rc != 0)
        if args.tests:
            shutil.rmtree(clone / ".venv", ignore_errors=True)
            # .ci/run's own venv; PATH's python is the interpreter that runs this script
            env_path = f"PATH={Path(py).parent}:$PATH"
            wall, rc, out = run_step(f"{env_path} bash .ci/run", clone, log)
            counts = _pytest_counts(out)
            summary["ci"] = {
                "s": round(wall, 1),
                "venv_mb": round(_size_mb(clone / ".venv")),
                "passed": counts.get("passed", 0),
                "pytest_s": counts["pytest_s"],
            }
            details["ci_ok"] = rc == 0
            details["pytest"] = counts
            print(f".ci/run: {wall:.0f} s, rc {rc}: {counts['line']}")
            status |= int(rc != 0)
    finally:
        if args.keep:
            print(f"kept {clone}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    main_ok = bool(details.get("install_ok")) and bool(details.get("demo_ok"))
    verdicts = {
        "main_job": verdict(main_ok, "the main job's install and demo succeed", main_ok, True)
    }
    if "ci" in summary:
        ci = summary["ci"]
        verdicts["ci"] = verdict(
            bool(details["ci_ok"]) and ci["s"] <= CI_LIMIT_S,
            ".ci/run passes on a fresh clone within 90 minutes (s)", ci["s"], CI_LIMIT_S,
        )  # fmt: skip
    # what the numbers depend on: the demo's code, the install's and CI's definitions, this script
    data = ["pyproject.toml", ".ci/run", "scripts/fresh_install.py"]
    write_result(args.out, "setup", prov=prov, module="scripts.demo", summary=summary,
                 verdicts=verdicts, data=data, details=details)  # fmt: skip
    print(f"wrote {args.out} (the commands' output: {log})")
    return status


if __name__ == "__main__":
    sys.exit(main())

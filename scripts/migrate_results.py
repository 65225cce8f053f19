"""One-off: bring the committed result files to the one schema of :mod:`scripts.provenance`.

Each file keeps its numbers; its summary, verdicts and tables are computed by the benchmark's
own ``summarise`` from the data the file holds (the function a re-run calls), and its
fingerprint is reconstructed from the commit it names: the import closure of the benchmark's
module in today's tree, with each file's blob hash at that commit (``git ls-tree``), marked
``reconstructed_from``. Files of a run that was made from a working tree, or that describe an
older design on purpose, become ``historical`` (not checked for staleness, not rendered).
The shipped checkpoints' ``config.json`` gain the commit they were trained from, recovered
from git history (:func:`recover_checkpoint_commits`). Run once, then deleted (git keeps it).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import zipfile
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

from scripts.provenance import REPO_ROOT, SCHEMA, _data_files, _jsonable, import_closure
from scripts.tables import markdown_table, read_csv

B = REPO_ROOT / "docs" / "benchmarks"
_PROV = ("command", "commit", "clean_tree", "date", "machine", "python", "versions")


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()  # fmt: skip


def full(commit: str) -> str:
    return git("rev-parse", commit.removesuffix("+dirty"))


_TREES: dict[str, dict[str, str]] = {}


def tree(commit: str) -> dict[str, str]:
    if commit not in _TREES:
        out = git("ls-tree", "-r", commit)
        _TREES[commit] = {line.split("\t")[1]: line.split()[2] for line in out.splitlines()}
    return _TREES[commit]


def reconstructed(module: str, commit: str, data: list[str] = ()) -> dict[str, Any]:
    files = import_closure([module])
    paths = sorted(set(files + _data_files(files, REPO_ROOT) + list(data)))
    t = tree(commit)
    table = {p: t.get(p, "absent") for p in paths}
    import hashlib

    digest = hashlib.sha256(json.dumps(table, sort_keys=True).encode()).hexdigest()[:12]
    return {"digest": digest, "files": table, "reconstructed_from": commit}


def prov_of(meta: dict[str, Any]) -> dict[str, Any]:
    p = dict(meta.get("provenance") or {})
    for k in _PROV:
        if k not in p and k in meta:
            p[k] = meta[k]
    commit = p.get("commit") or meta.get("git_commit") or meta.get("code")
    clean = p.get("clean_tree", meta.get("tree_clean"))
    if isinstance(commit, str) and commit.endswith("+dirty"):
        clean = False
    p["commit"] = full(commit)
    p["clean_tree"] = bool(clean) if clean is not None else None
    return p


def write(path: Path, name: str, meta: dict[str, Any], module: str, res: dict[str, Any],
          data: list[str] = (), keep: dict[str, Any] | None = None) -> None:  # fmt: skip
    prov = prov_of(meta)
    doc = {"schema": SCHEMA, "name": name, "provenance": prov,
           "fingerprint": reconstructed(module, prov["commit"], data),
           "summary": res.get("summary", {}), "verdicts": res.get("verdicts", {}),
           "tables": res.get("tables", {}), **(keep or {})}  # fmt: skip
    path.write_text(json.dumps(_jsonable(doc), indent=1, ensure_ascii=False) + "\n")
    print("wrote", path.relative_to(REPO_ROOT), name)


def rest(meta: dict[str, Any], *drop: str) -> dict[str, Any]:
    skip = (
        *_PROV,
        "provenance",
        "git_commit",
        "tree_clean",
        "code",
        "schema",
        "name",
        "fingerprint",
        "summary",
        "verdicts",
        "tables",
        *drop,
    )
    return {k: v for k, v in meta.items() if k not in skip}


def ckpt_data(names: list[str]) -> list[str]:
    return [f"checkpoints/{n}/{f}" for n in names
            for f in ("model.zip", "vecnormalize.pkl", "config.json")]  # fmt: skip


ALL_CKPTS = sorted(p.name for p in (REPO_ROOT / "checkpoints").iterdir() if p.is_dir())


def main() -> None:
    from scripts import (
        ablation,
        bench_env_step,
        bench_filter,
        bench_mfipc,
        grid_time,
        rl_reward_scale,
        rl_table,
        robot,
        robustness,  # fmt: skip
        tracking_gap,
    )
    from scripts import reproduce as rep

    # the ablation
    meta = json.loads((B / "ablation/ablation.json").read_text())
    rows = read_csv(B / "ablation/ablation.csv")
    write(B / "ablation/ablation.json", "abl", meta, "scripts.ablation",
          ablation.summarise(rows, meta), keep={**rest(meta), "data_files": ["ablation.csv"]})  # fmt: skip
    (B / "ablation/ablation.md").unlink(missing_ok=True)

    # the robustness grid (one seed then)
    meta = json.loads((B / "robustness/robustness.json").read_text())
    rows = [{**r, "seed": 0} for r in read_csv(B / "robustness/robustness.csv")]
    m = {**rest(meta), "seeds": {"development": 0, "held_out": None}}
    write(B / "robustness/robustness.json", "rob", meta, "scripts.robustness",
          robustness.summarise(rows, m), keep={**m, "data_files": ["robustness.csv"]})  # fmt: skip
    (B / "robustness/robustness.md").unlink(missing_ok=True)

    # the filter's cost
    meta = json.loads((B / "filter/cost/meta.json").read_text())
    ren = {"paper: filtered/bare step": "paper", "seven_joints: filtered/bare step": "seven_joints",
           "infeasible inputs, n=1, solver=exact": "infeasible1",
           "infeasible inputs, n=7, solver=exact": "infeasible7"}  # fmt: skip
    rows = [{k: v for k, v in r.items() if v is not None and not k.startswith("v1_")}
            | {"case": ren[r["case"]]} for r in read_csv(B / "filter/cost/bench_filter_cost.csv")]  # fmt: skip
    rows = bench_filter._named(rows)
    write(B / "filter/cost/bench_filter.json", "cost", meta, "scripts.bench_filter",
          bench_filter.summarise(rows), keep={"rows": rows})  # fmt: skip
    for f in ("meta.json", "bench_filter_cost.csv", "bench_filter.md"):
        (B / "filter/cost" / f).unlink()

    # MFIPC and the baselines, the variants, the estimator
    for d, name in (("mfipc_50", "mfipc50"), ("mfipc_50_variants", "variants"),
                    ("mfipc_estimator", "mfest")):  # fmt: skip
        meta = json.loads((B / "filter" / d / "meta.json").read_text())
        rows = read_csv(B / "filter" / d / "bench_mfipc_curves.csv")
        write(B / "filter" / d / "bench_mfipc.json", name, meta, "scripts.bench_mfipc",
              bench_mfipc.summarise(rows, meta),
              keep={**rest(meta), "data_files": ["bench_mfipc_curves.csv"]})  # fmt: skip
        (B / "filter" / d / "meta.json").unlink()
        (B / "filter" / d / "bench_mfipc.md").unlink(missing_ok=True)

    # RL: the table (its inputs' fingerprints reconstructed from their commits) and the reward
    meta = json.loads((B / "rl/table/meta.json").read_text())
    rows = read_csv(B / "rl/table/table.csv")
    for r in rows:
        r["iterations_to_reference"] = r["iterations_to_reference"] or ""
    res = rl_table.summarise(rows)
    doc_inputs = {}
    for inp in meta["inputs"]:
        run_meta = json.loads((REPO_ROOT / inp["run"] / "meta.json").read_text())
        names = [Path(c).name for c in json.loads((REPO_ROOT / inp["run"] / "args.json")
                                                  .read_text()).get("checkpoints") or []]  # fmt: skip
        fp = reconstructed("scripts.eval_rl", full(run_meta["commit"]), ckpt_data(names))
        run_meta["fingerprint"] = fp
        (REPO_ROOT / inp["run"] / "meta.json").write_text(json.dumps(run_meta, indent=2) + "\n")
        for p, blob in fp["files"].items():
            doc_inputs[p] = blob if doc_inputs.get(p, blob) == blob else "mixed"
    write(B / "rl/table/meta.json", "rl", meta, "scripts.rl_table", res,
          keep={**rest(meta), "data_files": ["table.csv"]})  # fmt: skip
    doc = json.loads((B / "rl/table/meta.json").read_text())
    for p, blob in doc_inputs.items():
        doc["fingerprint"]["files"][p] = (blob if doc["fingerprint"]["files"].get(p, blob) == blob
                                          else "mixed")  # fmt: skip
    (B / "rl/table/meta.json").write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
    for f in ("table.md", "compact.md"):
        (B / "rl/table" / f).unlink(missing_ok=True)
    shutil.rmtree(B / "rl/probe")  # evaluated checkpoints that were never committed
    meta = json.loads((B / "rl/reward_scale/reward_scale.json").read_text())
    write(B / "rl/reward_scale/reward_scale.json", "reward", meta, "scripts.rl_reward_scale",
          {"summary": rl_reward_scale.summarise(meta["returns"])}, keep=rest(meta))  # fmt: skip

    # the comparison table: the cells of the run's code, the older ones deleted
    meta = json.loads((B / "compare/paper_20/run.json").read_text())
    cells = B / "compare/paper_20/cells"
    commit = meta["commit"][:7]
    for f in sorted(cells.glob("*.json")):
        c = json.loads(f.read_text())
        if c["result"]["git"] != commit:
            f.unlink()
            f.with_suffix(".npz").unlink(missing_ok=True)
    from scripts.comparison import markdown_table as cmp_table

    rows = read_csv(B / "compare/paper_20/comparison.csv")
    codes = sorted({json.loads(f.read_text())["config"]["code"] for f in cells.glob("*.json")})
    note = (f"({meta['summary']}; cells of code fingerprint {', '.join(codes)}, commits "
            f"{commit}. Filter cost: median filtered env step / median bare env step, timed in "
            f"the same steps. Env noise: {meta['noise']}.)")  # fmt: skip
    write(B / "compare/paper_20/run.json", "compare", meta, "scripts.compare",
          {"tables": {"main": f"{cmp_table(rows)}\n\n{note}"}}, ckpt_data(ALL_CKPTS),
          keep={**rest(meta), "sweep": meta["summary"], "cell_commits": [commit]})  # fmt: skip
    # the reproduction's cells: the same for the one run that claims.json came from
    meta = json.loads((B / "reproduce/claims.json").read_text())
    for f in sorted((B / "reproduce/cells").glob("*.json")):
        c = json.loads(f.read_text())
        if not meta["commit"].startswith(c["result"]["git"].removesuffix("+dirty")):
            f.unlink()
            f.with_suffix(".npz").unlink(missing_ok=True)
    labels = {"DHI-CBF + MFIPC": "project", "IL-CBF + MFIPC": "ilcbf"}
    measured = {}
    for label, m in meta["methods"].items():
        m = dict(m)
        m["all_iterations"] = m.pop("summary_all_iterations")
        measured[labels[label]] = m
    verdicts = rep.judge(measured)
    names = {r: rep.ROLES[r][2] for r in measured}
    tables = {"methods": rep.methods_table(measured, names, meta["iterations"]),
              "verdicts": rep.verdicts_table(verdicts, measured, names)}  # fmt: skip
    write(B / "reproduce/claims.json", "claims", meta, "scripts.reproduce",
          {"summary": {"iterations": meta["iterations"]}, "verdicts": verdicts, "tables": tables},
          keep={"scenario": meta["scenario"], "methods": {r: {"label": names[r], **m}
                                                          for r, m in measured.items()}})  # fmt: skip
    (B / "reproduce/figures.md").unlink(missing_ok=True)

    # behind franky
    meta = json.loads((B / "robot/robot.json").read_text())
    write(B / "robot/robot.json", "robot", meta, "scripts.robot", robot.summarise(meta),
          keep=rest(meta))  # fmt: skip

    # the fuzz runs (one seed then: the held-out run needs a re-run)
    for f, name in (("fuzz.json", "fuzz"), ("fuzz_light.json", "fuzz_light")):
        meta = json.loads((B / "robustness" / f).read_text())
        run = {k: meta[k] for k in ("cases", "failures", "by_delay")}
        run.update(seed=int(re.search(r"--seed (\d+)", meta["command"]).group(1)),
                   worst=meta["worst"][0]["excess"] if meta["worst"] else 0.0,
                   worst_cases=meta["worst"])  # fmt: skip
        from scripts.fuzz_filter import by_delay_table

        write(B / "robustness" / f, name, meta, "scripts.fuzz_filter",
              {"summary": {"development": {k: run[k] for k in ("seed", "cases", "failures",
                                                                "worst")}},
               "tables": {"by_delay": by_delay_table({"development": run})}},
              keep={"runs": {"development": run}, "wall_s": meta.get("wall_seconds")})  # fmt: skip

    # the environment's step, the loop, the grid's time, the RL step share and vector env
    for f, name in (("paper.json", "env_paper"), ("seven_joints.json", "env_seven")):
        meta = json.loads((B / "env" / f).read_text())
        short = {"bare mj_step": "bare", "env.step (unwrapped)": "unwrapped",
                 "env.step (gym.make)": "made", "env.step (unwrapped, general path)": "general"}  # fmt: skip
        summary: dict[str, Any] = {"repeats": meta["repeats"]} if name == "env_paper" else {}
        for k, us in meta["median_us"].items():
            summary[short[k]] = {"us": us} if short[k] == "bare" else {
                "us": us, "ratio": meta["ratio_median"][k]}  # fmt: skip
        from scripts.provenance import verdict

        worst = max(meta["ratio_median"].values())
        write(B / "env" / f, name, meta, "scripts.bench_env_step",
              {"summary": summary, "verdicts": {"ratio": verdict(
                  worst <= bench_env_step.TARGET_RATIO, "the slowest env step over a bare "
                  "mj_step, median", worst, bench_env_step.TARGET_RATIO)}},
              keep=rest(meta))  # fmt: skip
    meta = json.loads((B / "filter/loop/bench_loop.json").read_text())
    write(B / "filter/loop/bench_loop.json", "loop", meta, "scripts.bench_loop",
          loop_summary(meta), keep=rest(meta))  # fmt: skip
    meta = json.loads((B / "compare/grid_wall_time.json").read_text())
    write(B / "compare/grid_wall_time.json", "grid", meta, "scripts.grid_time",
          {"summary": grid_time.summarise(meta)}, ckpt_data(["residual_pd_sac_s0"]),
          keep=rest(meta))  # fmt: skip
    from scripts.bench_rl_step import share_table
    from scripts.bench_vec_env import vec_table

    meta = json.loads((B / "rl/step_share/step_share.json").read_text())
    r0 = meta["results"][0]
    write(B / "rl/step_share/step_share.json", "rlstep", meta, "scripts.bench_rl_step",
          {"summary": {"n_envs": r0["n_envs"], "timesteps": r0["timesteps"]},
           "tables": {"main": share_table(meta["results"])}}, keep=rest(meta))  # fmt: skip
    meta = json.loads((B / "rl/vec_env/bench_vec_env.json").read_text())
    write(B / "rl/vec_env/bench_vec_env.json", "vec", meta, "scripts.bench_vec_env",
          {"summary": {"n_envs": max(r["n_envs"] for r in meta["results"])},
           "tables": {"main": vec_table(meta["results"])}}, ckpt_data(["residual_pd_sac_s0"]),
          keep=rest(meta))  # fmt: skip
    meta = json.loads((B / "tracking/tracking_gap.json").read_text())
    write(B / "tracking/tracking_gap.json", "tracking", meta, "scripts.tracking_gap",
          tracking_gap.summarise(meta), keep=rest(meta))  # fmt: skip

    # the records of older code, kept on purpose: historical
    old = [*(B / "robustness/design").glob("*.json"), *(B / "robot/v1_filter").rglob("*.json"),
           *(B / "robot/design").glob("*.json")]  # fmt: skip
    for f in sorted(old):
        meta = json.loads(f.read_text())
        rel = f.relative_to(B).with_suffix("").as_posix().replace("/", "_")
        p = prov_of(meta)
        doc = {"schema": SCHEMA, "name": rel, "provenance": p, "historical": (
            "a record of an earlier design, kept for docs/benchmarks' README: not re-run"),
               "fingerprint": reconstructed("scripts.fuzz_filter" if "design" in rel
                                            else "scripts.robot", p["commit"]),
               "summary": {}, "verdicts": {}, "tables": {}, **rest(meta)}  # fmt: skip
        f.write_text(json.dumps(_jsonable(doc), indent=1, ensure_ascii=False) + "\n")
        print("historical", f.relative_to(REPO_ROOT))
    recover_checkpoint_commits()


def loop_summary(meta: dict[str, Any]) -> dict[str, Any]:
    """bench_loop.json (scripts/bench_loop.py, not rewritten here): the loop table and its
    verdicts against 2× / 3× a bare mj_step."""
    from scripts.provenance import verdict

    by = {(r["scenario"], r["backend"]): r for r in meta["results"]}
    names = {"paper": "one joint", "multi_joint": "two joints", "seven_joints": "seven joints"}
    head = ["loop / bare `mj_step`", *(
        f"{names[s]} (bare {by[(s, 'fused')]['bare_us_per_step_median']:.2g} µs, compiled "
        f"{by[(s, 'fused')]['compiled_bare_us_per_step_median']:.2g})" for s in names)]  # fmt: skip
    body = []
    for b, label in (("python", "Python step, Python loop"), ("numba", "compiled step, Python loop"),
                     ("fused", "compiled loop")):  # fmt: skip
        cells = []
        for s in names:
            r = by[(s, b)]
            if b == "fused":
                cells.append(f"**{r['ratio_median']:.2f}×** ({r['ratio_to_compiled_bare_median']:.2f}× "
                             "the compiled replay)")  # fmt: skip
            else:
                cells.append(f"{r['ratio_median']:.2f}× (filter {r['filter_us_per_step_median']:.2g} "
                             "µs/step)")  # fmt: skip
        body.append([label, *cells])
    p, s = by[("paper", "fused")]["ratio_median"], by[("seven_joints", "fused")]["ratio_median"]
    return {
        "summary": {"iterations": meta["settings"]["iterations"],
                    "numba": meta["provenance"]["versions"].get("numba"),
                    "ratio": {"paper": p, "seven": s}},
        "verdicts": {"paper": verdict(p <= 2.0, "compiled loop / bare mj_step, one joint", p, 2.0),
                     "seven": verdict(s <= 3.0, "compiled loop / bare mj_step, seven joints", s, 3.0)},
        "tables": {"main": markdown_table(head, body)},
    }  # fmt: skip


def recover_checkpoint_commits() -> None:
    """Each shipped checkpoint's config.json gains the commit its training ran from: training
    started ``wall_time_s`` before ``model.zip`` was written (the time of its ``data`` member,
    UTC), and the commit is the newest one on the first-parent history of the commit that
    committed this ``model.zip`` whose commit time is before that start (the branch's head when
    the training started). Whether that tree was clean is not known: ``clean_tree`` null."""
    for d in sorted((REPO_ROOT / "checkpoints").iterdir()):
        cfg_path = d / "config.json"
        if not cfg_path.is_file():
            continue
        cfg = json.loads(cfg_path.read_text())
        if cfg.get("commit"):
            continue
        saved = datetime(*zipfile.ZipFile(d / "model.zip").getinfo("data").date_time,
                         tzinfo=timezone.utc)  # fmt: skip
        start = saved - timedelta(seconds=float(cfg["wall_time_s"]))
        added = git("log", "-1", "--format=%H", "--", f"checkpoints/{d.name}/model.zip")
        commit = git("rev-list", "--first-parent", "-1", f"--before={start.isoformat()}", added)
        cfg["commit"] = commit
        cfg["clean_tree"] = None
        cfg["commit_source"] = (
            f"recovered from git history: the newest commit on the first-parent history of "
            f"{added[:10]} (which committed model.zip) made before the training started, "
            f"{start.isoformat(timespec='seconds')} (model.zip written "
            f"{saved.isoformat(timespec='seconds')} minus wall_time_s); the tree's cleanliness "
            "then is not known"
        )
        cfg_path.write_text(json.dumps(cfg, indent=2) + "\n")
        print("checkpoint", d.name, commit[:10], git("log", "-1", "--format=%cI %s", commit)[:80])


if __name__ == "__main__":
    main()

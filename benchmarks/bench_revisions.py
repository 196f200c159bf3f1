"""No slower than before: batchik's own rows of bench_ik, bench_tasks, bench_wholebody and
bench_collision in this tree beside a git ref, interleaved, the fastest of ``--repeats`` each.

Each tree runs its OWN copy of every benchmark script (its API, its targets: every script draws its
targets from fixed seeds, so both trees solve the same ones) in its own subprocess, with only the
batchik solver selected; the runs take turns tree by tree and benchmark by benchmark, so that a slow
spell of the shared host falls on both. The table gives each row's targets/s in both trees, their
ratio (this tree / base) and the success rates judged by each script's Pinocchio check.

Run:  .venv/bin/python benchmarks/bench_revisions.py [--base REF] [--repeats 3] [--quick]
Results: benchmarks/out/bench_revisions.json and .md (``--out`` to change).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT = HERE / "out"

BENCHES = {
    # name: (script, arguments selecting batchik only, row key fields)
    "ik": ("bench_ik.py", ["--peers", "batchik", "--sizes", "1000,10000", "--repeats", "1"], ("robot", "B")),
    "tasks": ("bench_tasks.py", ["--n-kinds", "1000", "--sizes", "1000", "--repeats", "1", "--base", "HEAD"],
              ("robot", "target", "B")),
    "wholebody": ("bench_wholebody.py", ["--solvers", "batchik", "--sizes", "1000", "--repeats", "1"],
                  ("robot", "B", "position_only")),
    "collision": ("bench_collision.py", ["--solvers", "batchik", "--n", "1000", "--repeats", "1",
                                         "--rate-samples", "100"], ("scene", "B")),
}
QUICK = {"ik": ["--sizes", "1000"], "wholebody": ["--sizes", "100", "--robots", "talos"],
         "collision": ["--n", "200", "--scenes", "panda_self"], "tasks": ["--n-kinds", "100"]}


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True).stdout.strip()


def _rows(name: str, data: dict) -> list[dict]:
    """The batchik rows of one benchmark's JSON, as ``{key, targets_per_s, success}``."""
    # the rows: the list of per-row dicts (bench_tasks' target kinds, the others' solver rows)
    marker = "target" if name == "tasks" else "solver"
    rows = next(v for v in data.values() if isinstance(v, list) and v and isinstance(v[0], dict) and marker in v[0])
    keys = BENCHES[name][2]
    out = []
    for r in rows:
        if name != "tasks" and r.get("solver") != "batchik":
            continue
        rate = r.get("targets_per_s") or r["n"] / r["wall_s"]
        success = r.get("success_tight", r.get("success"))
        out.append({"key": " ".join(str(r.get(k)) for k in keys if k in r), "targets_per_s": rate,
                    "success": success})
    return out


def _run(tree: Path, name: str, extra: list[str], folder: Path) -> list[dict]:
    script, args, _ = BENCHES[name]
    out = folder / name
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    cmd = [sys.executable, str(tree / "benchmarks" / script), *args, *extra, "--out", str(out)]
    run = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=3600)
    if run.returncode != 0:
        raise RuntimeError(f"{script} in {tree} failed:\n{run.stderr[-2000:]}")
    return _rows(name, json.loads((out / script.replace(".py", ".json")).read_text()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="9f15e60", help="git ref to compare with (default 9f15e60)")
    ap.add_argument("--benches", default=",".join(BENCHES), help=f"comma list from {','.join(BENCHES)}")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="smoke run: small sizes, 1 repeat")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    benches = args.benches.split(",")
    unknown = sorted(set(benches) - set(BENCHES))
    if unknown:
        raise SystemExit(f"--benches: unknown {unknown}; choose from {sorted(BENCHES)}")
    repeats = 1 if args.quick else args.repeats
    base_tree = Path(tempfile.mkdtemp(prefix="batchik-base-"))
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(base_tree), args.base],
                   check=True, capture_output=True)
    trees = {"this tree": ROOT, args.base: base_tree}
    best: dict[tuple[str, str, str], dict] = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for rep in range(repeats):
                for name in benches:
                    order = list(trees) if rep % 2 == 0 else list(trees)[::-1]
                    for label in order:
                        log(f"[{rep + 1}/{repeats}] {name} in {label}")
                        rows = _run(trees[label], name, QUICK.get(name, []) if args.quick else [],
                                    Path(tmp) / label.replace(" ", "_") / str(rep))
                        for r in rows:
                            k = (name, r["key"], label)
                            if k not in best or r["targets_per_s"] > best[k]["targets_per_s"]:
                                best[k] = r
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base_tree)], capture_output=True)
    table = []
    for name in benches:
        keys = sorted({k for (b, k, _) in best if b == name})
        for key in keys:
            new, old = best.get((name, key, "this tree")), best.get((name, key, args.base))
            table.append({"bench": name, "row": key,
                          "this_tree_per_s": new and new["targets_per_s"], "base_per_s": old and old["targets_per_s"],
                          "ratio": new and old and new["targets_per_s"] / old["targets_per_s"],
                          "success_this_tree": new and new["success"], "success_base": old and old["success"]})
    env = {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           "tree": _git("rev-parse", "--short", "HEAD") + (" (src modified)" if _git("status", "--porcelain", "src") else ""),
           "base": _git("rev-parse", "--short", args.base), "cpus": os.cpu_count(), "repeats": repeats}

    def f(v, spec):
        return "-" if v is None else format(v, spec)

    lines = [f"# batchik against {args.base}: batchik's rows, fastest of {repeats}, interleaved", "",
             f"- date {env['date']}; tree {env['tree']}; base {env['base']}; {env['cpus']} CPUs", "",
             "| bench | row | this tree /s | base /s | ratio | success (this / base) |", "|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['bench']} | {r['row']} | {f(r['this_tree_per_s'], ',.0f')} | {f(r['base_per_s'], ',.0f')} | "
                     f"{f(r['ratio'], '.2f')} | {f(r['success_this_tree'], '.4f')} / {f(r['success_base'], '.4f')} |")
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_revisions.md").write_text(text)
    (out / "bench_revisions.json").write_text(json.dumps({"environment": env, "rows": table}, indent=1))


if __name__ == "__main__":
    main()

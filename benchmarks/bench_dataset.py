"""Benchmark: IK dataset generation (``batchik.generate_dataset``) on the engines, and its verification.

Runs ("peers", all in this run, on the same targets: the same --seed gives the same targets and,
the engines being bit-identical, the same rows, which the script checks by comparing shard hashes):
  inline    engine local, --workers 1: pieces solved one after the other in this process
  pool      engine local, --workers W (default: the CPU count): a process pool
  ray       engine ray, a local Ray with W CPUs (skipped when ray is not installed)
  verify    batchik.verify_dataset on the pool's dataset: every row re-judged by Pinocchio (float64)
and the acceptance run: --big-n Panda targets (default 200,000), best mode, default seeds, pool.
Then one multi-solution run: UR5, solutions "all", 64 seeds, --all-n targets.

Every task runs torch on one thread (the price of bit-identical datasets across engines); rows/s
is this run's rows over its wall time, start-up of workers included.

Run:  .venv/bin/python benchmarks/bench_dataset.py             (a few minutes on 2 CPUs)
      .venv/bin/python benchmarks/bench_dataset.py --quick     (smoke run)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import batchik
from batchik.datasets import read_manifest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ik import OUT, _version, environment, header_lines, log  # noqa: E402


def one_run(name: str, robot: str, n: int, out: Path, **kw) -> dict:
    log(f"--- {name}: {robot}, {n:,} targets, {kw}")
    t0 = time.perf_counter()
    info = batchik.generate_dataset(robot, n, out, progress="log", **kw)
    wall = time.perf_counter() - t0
    m = read_manifest(out)
    return {
        "run": name, "robot": robot, "targets": info.targets, "rows": info.rows,
        "solutions": info.settings.solutions, "seeds": info.settings.solve.seeds_per_target,
        "engine": kw.get("engine", "local"), "workers": kw.get("workers"),
        "wall_s": wall, "rows_per_s": info.rows / wall, "targets_per_s": info.targets / wall,
        "success_rate": info.success_rate, "shard_hashes": [m.shards[i].sha256 for i in sorted(m.shards)],
    }


def verify_run(out: Path) -> dict:
    log(f"--- verify {out}")
    t0 = time.perf_counter()
    rep = batchik.verify_dataset(out)
    wall = time.perf_counter() - t0
    return {"run": "verify", "rows": rep.rows, "targets": rep.targets, "wall_s": wall, "rows_per_s": rep.rows / wall,
            "success_rate": rep.solved_targets / rep.targets, "ok": rep.ok, "pos_err_p99": rep.pos_err["p99"],
            "rot_err_p99": rep.rot_err["p99"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20_000, help="Panda targets of the engine comparison")
    ap.add_argument("--big-n", type=int, default=200_000, help="Panda targets of the acceptance run")
    ap.add_argument("--all-n", type=int, default=500, help="UR5 targets of the solutions='all' run")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--shard-size", type=int, default=100_000)
    ap.add_argument("--quick", action="store_true", help="n 2000, big-n 5000, all-n 50")
    ap.add_argument("--out", type=Path, default=OUT, help="results folder (default benchmarks/out)")
    args = ap.parse_args(argv)
    if args.quick:
        args.n, args.big_n, args.all_n = 2000, 5000, 50
    env = environment()
    env["versions"].pop("roboticstoolbox", None)
    env["versions"].update(pyarrow=_version("pyarrow"), ray=_version("ray"))
    env["loadavg_start"] = list(os.getloadavg())
    rows: list[dict] = []
    common = dict(shard_size=min(args.shard_size, args.n), seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows.append(one_run("inline", "panda", args.n, tmp / "inline", workers=1, **common))
        rows.append(one_run("pool", "panda", args.n, tmp / "pool", workers=args.workers, **common))
        try:
            import ray  # noqa: F401

            rows.append(one_run("ray", "panda", args.n, tmp / "ray", engine="ray", workers=args.workers, **common))
        except ImportError:
            log("ray not installed: skipped")
        same = len({tuple(r["shard_hashes"]) for r in rows}) == 1
        rows.append(verify_run(tmp / "pool"))
        rows.append(one_run("pool (acceptance)", "panda", args.big_n, tmp / "big", workers=args.workers,
                            shard_size=args.shard_size, seed=1))
        rows.append(one_run("pool, all solutions", "ur5", args.all_n, tmp / "all", workers=args.workers,
                            solutions="all", seeds_per_target=64, shard_size=args.all_n, batch_size=100, seed=2))
    for r in rows:
        r.pop("shard_hashes", None)

    head = ["run", "robot", "solutions", "seeds", "targets", "rows", "wall s", "rows/s", "success %"]
    table = [head, ["---"] * len(head)]
    for r in rows:
        table.append([r["run"], r.get("robot", "panda"), r.get("solutions", "-"), str(r.get("seeds", "-")),
                      f"{r['targets']:,}", f"{r['rows']:,}", f"{r['wall_s']:.1f}", f"{r['rows_per_s']:,.0f}",
                      f"{100 * r['success_rate']:.2f}"])
    md = "\n".join("| " + " | ".join(row) + " |" for row in table)
    notes = [
        f"- the three engines wrote byte-identical shards: {'yes' if same else 'NO'}",
        "- success: targets with a row that Pinocchio (float64) judges within 1e-5 m / 1e-4 rad and the limits;"
        " 'verify' re-judged every row of the pool's dataset (ok: "
        f"{next(r for r in rows if r['run'] == 'verify')['ok']})",
        "- rows/s include worker start-up; every task runs torch on one thread; shared 2-vCPU host (noisy)",
    ]
    text = "\n".join(["# bench_dataset", "", *header_lines(env), "", md, "", *notes, ""])
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_dataset.md").write_text(text)
    (args.out / "bench_dataset.json").write_text(json.dumps({"environment": env, "argv": sys.argv[1:],
                                                             "identical_engines": same, "runs": rows}, indent=1))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())

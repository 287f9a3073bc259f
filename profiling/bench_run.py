"""Wall time of the main job (`python eval/run.py pruner=ours ratio=0.9`) under several setups, side by side in
one run: this tree with its defaults, this tree in one process, an earlier commit, each idle or next to a
competing CPU-bound process; and whether every setup chose the same actions.

    python profiling/bench_run.py --baseline 9464cc3                    # before / after, idle
    python profiling/bench_run.py --baseline 9464cc3 --busy after       # + this tree next to a busy process
    python profiling/bench_run.py --episodes 40 --setups after one      # a quick look

Setups: `after` (this tree, `eval.workers=auto`), `one` (this tree, `eval.workers=1 eval.threads=auto`) and
`before` (the `--baseline` commit, checked out in a temporary git worktree, with its own defaults). `--busy`
repeats the named setups with one `python -c "while True: pass"` process running. Setups run in turn, each
in a fresh process and output folder; ms/step is wall time over the environment steps of all episodes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from eval.analysis.markdown import markdown_table
from eval.paths import ROOT
from eval.records import read_jsonl

JOB = ["pruner=ours", "ratio=0.9", "logger=none"]
SETUPS = {"after": [], "one": ["eval.workers=1", "eval.threads=auto"], "before": []}


def run_job(tree: Path, overrides: list[str], out: Path, busy: bool) -> dict:
    """One main job in `tree` (its own code and checkpoint), optionally next to a busy process: wall seconds,
    env steps, SR, SPL, the actions of every episode, and the workers x threads it reports."""
    competitor = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    env = {**os.environ, "PYTHONPATH": str(tree), "WANDB_MODE": "disabled"}
    cmd = [sys.executable, "eval/run.py", *JOB, *overrides, f"out_dir={out}"]
    start = time.perf_counter()
    try:
        res = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    finally:
        if competitor is not None:
            competitor.kill()
            competitor.wait()
    wall = time.perf_counter() - start
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed in {tree}:\n{res.stderr[-3000:]}")
    (folder,) = {p.parent for p in out.rglob("summary.json")}  # the run folder, however the tree names it
    records, _ = read_jsonl(folder / "episodes.jsonl")
    summary = json.loads((folder / "summary.json").read_text())
    return {
        "wall": wall,
        "steps": sum(len(r["actions"]) for r in records),
        "sr": summary["success"],
        "spl": summary["spl"],
        "actions": {str(r["episode_id"]): r["actions"] for r in records},
        "procs": f"{summary.get('workers', 1)} x {summary.get('threads', '-')}",
    }


def table(results: list[tuple[str, dict]]) -> str:
    """Markdown: one row per setup, times relative to the first row, same actions as the first row."""
    base = results[0][1]
    rows = []
    for name, r in results:
        rows.append(
            [
                name,
                r["procs"],
                f"{r['wall']:.0f}",
                f"{r['steps'] / r['wall']:.0f}",
                f"{1e3 * r['wall'] / r['steps']:.2f}",
                f"{base['wall'] / r['wall']:.2f}x",
                f"{r['sr']:.1f} / {r['spl']:.1f}",
                "yes" if r["actions"] == base["actions"] else "no",
            ]
        )
    head = [
        "setup",
        "workers x threads",
        "wall (s)",
        "steps/s",
        "ms/step",
        "speed vs first",
        "SR / SPL",
        "same actions",
    ]
    return "\n".join(markdown_table(head, rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="git revision for the `before` setup")
    ap.add_argument(
        "--setups", nargs="+", default=None, choices=list(SETUPS), help="default: before (with --baseline), after"
    )
    ap.add_argument(
        "--busy", nargs="*", default=[], choices=list(SETUPS), help="setups to repeat next to a busy process"
    )
    ap.add_argument("--episodes", type=int, default=300, help="episodes of the job (dataset.count, >= 1)")
    args = ap.parse_args()
    setups = args.setups or (["before", "after"] if args.baseline else ["after"])
    if "before" in setups + args.busy and not args.baseline:
        ap.error("the `before` setup needs --baseline REV")
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    work = Path(tempfile.mkdtemp(prefix="bench_run_"))
    try:
        trees = {"after": ROOT, "one": ROOT}
        if args.baseline:
            trees["before"] = work / "baseline"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(trees["before"]), args.baseline],
                           check=True, capture_output=True)  # fmt: skip
        plan = [(s, False) for s in setups] + [(s, True) for s in args.busy]
        results = []
        for i, (setup, busy) in enumerate(plan):
            name = setup + (", busy" if busy else "")
            overrides = [*SETUPS[setup], f"dataset.count={args.episodes}"]
            results.append((name, run_job(trees[setup], overrides, work / f"run{i}", busy)))
            print(f"{name}: {results[-1][1]['wall']:.0f} s", file=sys.stderr, flush=True)
        print(table(results))
    finally:
        if args.baseline:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(work / "baseline")],
                           capture_output=True)  # fmt: skip
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

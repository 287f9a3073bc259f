"""The embedded benchmark of one checkpoint end to end: Table I (unpruned, then every pruner at every
ratio, on held-out MiniWorld goal episodes), how each run fails, the efficiency table and Figure 1.

    python tools/embedded_benchmark.py                 # the shipped agent: runs in outputs/embedded, results/embedded
    python tools/embedded_benchmark.py --checkpoint outputs/zoo --runs outputs/t1 --out outputs/t1/results
    python tools/embedded_benchmark.py --dry-run        # print the commands

The recipe is `conf/experiment/embedded_table1.yaml` (the zoo agent's settings, the methods and ratios of its
sweep). The evaluation runs (`eval/run.py`, one folder `<pruner>_r<ratio>` each under `--runs`) go `--jobs` at a time,
one thread each; a rerun resumes the unfinished runs (`eval/run.py` resumes its folder; a finished one ends at
once), so an interrupted benchmark loses at most its runs' last episodes. Then `tools/collect.py` (with
each method's paired differences to `random`, when it runs), `tools/failures.py`, `tools/goal_coverage.py`,
`profiling/run.py` and `tools/figures.py` write to `--out` (tables and figures only; every step's log goes to
`--runs`/logs).
Exits non-zero when a step fails (after the others ran: the tables list the runs that are missing).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import yaml
from hydra import compose, initialize_config_dir

from eval.analysis import reference
from eval.paths import ROOT

EXPERIMENT = "embedded_table1"


def recipe() -> tuple[list[str], list[float], dict]:
    """The methods, ratios and in-LLM pruners' settings of `conf/experiment/embedded_table1.yaml`."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[f"+experiment={EXPERIMENT}"], return_hydra_config=True)
    params = cfg.hydra.sweeper.params
    return params.pruner.split(","), [float(r) for r in str(params.ratio).split(",")], dict(cfg.in_llm)


def write_recipe(args) -> Path:
    """`recipe.yaml` in `--out`: the resolved model, env and dataset settings of the runs, by which a later run
    of the same agent on the same episodes finds these tables (`eval.analysis.reference`)."""
    overrides = [f"+experiment={EXPERIMENT}", f"model.checkpoint={args.checkpoint}", f"dataset.count={args.episodes}"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "recipe.yaml"
    path.write_text(yaml.safe_dump(reference.recipe(cfg), sort_keys=False))
    return path


def evaluations(args) -> list[tuple[str, list[str]]]:
    """(run name, command) of every evaluation run: unpruned first, then each pruner at each ratio."""
    base = [sys.executable, "eval/run.py", f"+experiment={EXPERIMENT}", f"model.checkpoint={args.checkpoint}"]
    base += [f"dataset.count={args.episodes}", f"out_dir={args.runs}", "eval.workers=1", "eval.threads=1"]
    runs = [("none_r0", [*base, "pruner=none", "ratio=0"])]
    for pruner in args.pruners:
        runs += [(f"{pruner}_r{r}", [*base, f"pruner={pruner}", f"ratio={r}"]) for r in args.ratios]
    return [(name, [*cmd, f"hydra.run.dir={args.runs}/{name}"]) for name, cmd in runs]  # one experiment: flat


def summaries(args) -> list[tuple[str, list[str]]]:
    """(step name, command) of the steps after the evaluation runs."""
    py, runs, out = sys.executable, str(args.runs), str(args.out)
    layers, renumber = "[" + ",".join(map(str, args.in_llm["layers"])) + "]", str(args.in_llm["renumber"]).lower()
    efficiency = [
        py,
        "profiling/run.py",
        f"model.checkpoint={args.checkpoint}",
        f"pruners=[{','.join(['none', *args.pruners])}]",
        *(f"pruner_args.{p}.layers={layers}" for p in ("sparsevlm", "pdrop")),  # the experiment's in-LLM stages
        f"pruner_args.mustdrop.llm_layers={layers}",
        *(f"+pruner_args.{p}.renumber={renumber}" for p in ("sparsevlm", "pdrop", "mustdrop")),
        *(
            f"pruner_args.{p}.llm_layer={args.in_llm['layer']}"
            for p in ("prunevid", "holitom")
            if "layer" in args.in_llm
        ),
        *([f"+pruner_args.dycoke.kv_layer={args.in_llm['decode_layer']}"] if "decode_layer" in args.in_llm else []),
        "repeats=20",
        "warmup=2",
        f"out_dir={out}",
        f"hydra.run.dir={runs}/profile",  # Hydra's own files stay out of the results folder
    ]
    coverage = [py, "tools/goal_coverage.py", str(args.checkpoint), "--episodes", str(args.episodes)]
    coverage += ["--paths", f"{runs}/none_r0", "--pruners", *args.pruners, "--ratios", *map(str, args.ratios)]
    coverage += ["--out", f"{out}/goal_coverage.md"]
    paired = ["--paired", "random"] if "random" in args.pruners else []  # each method against random choice
    return [
        ("table", [py, "tools/collect.py", runs, "--stderr", "--out", out, *paired]),
        ("failures", [py, "tools/failures.py", runs, "--workers", str(args.jobs), "--out", out]),
        ("coverage", coverage),
        ("efficiency", efficiency),
        ("figures", [py, "tools/figures.py", f"{out}/table1.csv", "--efficiency", f"{out}/efficiency.csv"]),
    ]


def run(name: str, command: list[str], log: Path, env: dict) -> int:
    """One command from the repository root, its output to `log`; its exit status."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        code = subprocess.run(command, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    print(f"{name}: {'done' if code == 0 else f'exit {code} (see {log})'}", flush=True)
    return code


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    pruners, ratios, in_llm = recipe()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="zoo/streamvln_zoo_miniworld", help="StreamVLN checkpoint folder")
    parser.add_argument("--runs", type=Path, default=ROOT / "outputs/embedded", help="folder of the run folders")
    parser.add_argument("--out", type=Path, default=ROOT / "results/embedded", help="folder of tables and figures")
    parser.add_argument("--episodes", type=int, default=300, help="held-out goal episodes per run (>= 1)")
    parser.add_argument("--jobs", type=int, default=2, help="evaluation runs at a time, one thread each (>= 1)")
    parser.add_argument("--pruners", nargs="+", default=pruners, help="registry names (default: the experiment's)")
    parser.add_argument("--ratios", nargs="+", type=float, default=ratios, help="pruning ratios in [0, 1)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands and stop")
    args = parser.parse_args(argv)
    args.in_llm = in_llm
    for key in ("episodes", "jobs"):
        if getattr(args, key) < 1:
            parser.error(f"--{key} must be >= 1, got {getattr(args, key)}")
    if not all(0 <= r < 1 for r in args.ratios):
        parser.error(f"--ratios must lie in [0, 1), got {args.ratios}")
    valid = sorted(p.stem for p in (ROOT / "conf/pruner").glob("*.yaml") if p.stem != "none")
    unknown = [p for p in args.pruners if p not in valid]
    if unknown:
        parser.error(f"unknown --pruners {unknown} (the unpruned run always comes first); valid: {', '.join(valid)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    runs, steps = evaluations(args), summaries(args)
    if args.dry_run:
        for name, command in [*runs, *steps]:
            print(f"{name}: {' '.join(command)}")
        return 0
    write_recipe(args)
    env = {**os.environ, "WANDB_MODE": os.environ.get("WANDB_MODE", "disabled")}
    with ThreadPoolExecutor(args.jobs) as pool:  # the runs are processes (one thread each); threads only wait
        codes = list(pool.map(lambda job: run(*job, args.runs / "logs" / f"{job[0]}.log", env), runs))
    codes += [run(name, command, args.runs / "logs" / f"{name}.log", env) for name, command in steps]
    return int(any(codes))


if __name__ == "__main__":
    sys.exit(main())

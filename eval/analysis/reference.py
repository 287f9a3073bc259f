"""What a finished run's number means: the unpruned and random rows of the same agent on the same episodes,
where a results folder holds them.

A results folder qualifies when its `recipe.yaml` (the resolved `model`, `env` and `dataset` settings of its
runs, written by `tools/embedded_benchmark.py`) equals the run's, null entries aside (null is a setting's
default, so a setting added later with a null default leaves older recipes valid), and its `table1.csv` has
complete rows over as many episodes as the run finished.
"""

from __future__ import annotations

import csv
from pathlib import Path

import yaml
from omegaconf import DictConfig, OmegaConf

from eval.metrics import standard_errors
from eval.paths import ROOT
from eval.records import read_jsonl

SECTIONS = ("model", "env", "dataset")  # the settings that decide which episodes and which agent
METRICS = (("SR", "success"), ("SPL", "spl"))


def recipe(cfg: DictConfig) -> dict:
    """The resolved settings of `cfg` that `recipe.yaml` records."""
    return {k: OmegaConf.to_container(cfg[k], resolve=True) for k in SECTIONS}


def settled(settings: dict) -> dict:
    """`settings` without its null entries (at every level): what a recipe comparison looks at."""
    return {k: settled(v) if isinstance(v, dict) else v for k, v in settings.items() if v is not None}


def known_rows(cfg: DictConfig, episodes: int, results: Path = ROOT / "results") -> tuple[Path, list[dict]] | None:
    """`(table1.csv, rows)` of the first results folder whose recipe matches `cfg`: the unpruned run and random
    at `cfg.ratio` (when the run sets no `keep`), each `{"label", "SR": (mean, stderr), "SPL": ...}`; None
    when no folder holds them."""
    for path in sorted(Path(results).glob("*/recipe.yaml")):
        table = path.parent / "table1.csv"
        if not table.exists() or settled(yaml.safe_load(path.read_text())) != settled(recipe(cfg)):
            continue
        with open(table, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r["status"] == "complete" and r["episodes"] == str(episodes)]
        wanted = [("none", None, "unpruned")]
        if cfg.keep is None and cfg.pruner.name != "random":
            wanted.append(("random", float(cfg.ratio), f"random r{cfg.ratio}"))
        found = []
        for method, ratio, label in wanted:
            cells = {
                r["metric"]: (float(r["value"]), float(r["stderr"]) if r["stderr"] else None)
                for r in rows
                if r["method"] == method and not r["keep"] and (ratio is None or float(r["ratio"]) == ratio)
            }
            if all(m in cells for m, _ in METRICS):
                found.append({"label": label, **{m: cells[m] for m, _ in METRICS}})
        if found:
            return table, found
    return None


def comparison(cfg: DictConfig, summary: dict, folder: Path, results: Path = ROOT / "results") -> list[str]:
    """Lines that put the SR and SPL of the run in `folder` next to the known rows of the same episodes ([] when
    none are known)."""
    known = known_rows(cfg, int(summary.get("episodes", 0)), results)
    if known is None:
        return []
    table, rows = known
    errors = standard_errors(read_jsonl(Path(folder) / "episodes.jsonl")[0])
    this = {m: (summary[key], errors.get(key)) for m, key in METRICS}
    lines = [f"same agent and episodes in {table.relative_to(ROOT) if table.is_relative_to(ROOT) else table}:"]
    width = max(len(r["label"]) for r in rows + [{"label": "this run"}])
    for row in [{"label": "this run", **this}, *rows]:
        cells = [f"{m} {row[m][0]:5.1f}" + (f" ± {row[m][1]:.1f}" if row[m][1] is not None else "") for m, _ in METRICS]
        lines.append(f"  {row['label']:<{width}}  " + "   ".join(cells))
    return lines

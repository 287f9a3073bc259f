"""Build the paper's Table I from evaluation run folders.

The command line is `tools/collect.py`.

Reads every run folder written by `eval/run.py` (`config.yaml`, `episodes.jsonl` or its
`episodes.<name>.jsonl` shards, `summary.json`, maybe `failed.txt`) under the given paths, read-only.
Rows are methods (unpruned first, then SparseVLM, DivPrune, VisPruner, ours, the rest by name),
column groups are pruning ratios, metrics SR / SPL / OS / nDTW (x100) and NE (m); the best value of
each column among the complete pruned runs is bold. A run without `summary.json` (or with a stale one)
but with finished episodes is *partial*: its means are recomputed from the episode records and marked
`*`. Failed runs, runs without episodes and sweep jobs without a folder are listed as missing. One
table per dataset. Writes `table1.md`, `table1.tex` and `table1.csv` (long format: one row per run
and metric, with the standard error of each mean) to `--out` (default: the input folder, or the
common parent of several); `--stderr` shows every value `± its standard error` in the tables too.
`--paired random` (repeatable) also writes `paired_random.md` / `.csv`: each method minus that one, per
column group and metric, on the episodes both runs finished, with paired standard errors.
"""

from __future__ import annotations

import csv
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from eval.analysis.markdown import markdown_table
from eval.metrics import aggregate, standard_errors
from eval.records import SHARDS, read_jsonl, shards_of

METRICS = {"SR": "success", "SPL": "spl", "OS": "oracle_success", "NE": "navigation_error", "nDTW": "ndtw"}
LOWER_IS_BETTER = {"NE"}
UNITS = {"SR": "%", "SPL": "%", "OS": "%", "NE": "m", "nDTW": "%"}
REFERENCE = "none"
PAPER_ORDER = (REFERENCE, "sparsevlm", "divprune", "vispruner", "ours")
DISPLAY = {
    "none": "Unpruned",
    "sparsevlm": "SparseVLM",
    "divprune": "DivPrune",
    "vispruner": "VisPruner",
    "ours": "Ours",
    "ours_diversity_only": "Ours (diversity only)",
    "ours_semantics_only": "Ours (semantics only)",
    "ours_merge": "Ours (merging)",
    "fastv": "FastV",
    "visionzip": "VisionZip",
    "tome": "ToMe",
    "pdrop": "PDrop",
    "random": "Random",
    "ours_attention": "Ours (attention importance)",
    "fastervlm": "FasterVLM",
    "cdpruner": "CDPruner",
    "dycoke": "DyCoke",
    "fastvid": "FastVID",
    "prunevid": "PruneVid",
    "holitom": "HoliTom",
    "mustdrop": "MustDrop",
    "dart": "DART",
}
RUN_FILES = ("config.yaml", "summary.json", "episodes.jsonl", "failed.txt")
CSV_FIELDS = (
    "dataset",
    "method",
    "ratio",
    "keep",
    "metric",
    "value",
    "stderr",
    "status",
    "episodes",
    "expected_episodes",
    "git_commit",
    "device",
    "run_dir",
)
FOLDER_RE = re.compile(r"^(?P<method>.+)_r(?P<ratio>[0-9]*\.?[0-9]+)$")
USABLE = ("complete", "partial")


@dataclass
class Run:
    """One run folder: what it evaluated, how far it got and its means (summary.json keys)."""

    folder: Path
    method: str
    ratio: float
    dataset: str
    keep: int | None = None
    status: str = "missing"  # complete | partial | failed | missing
    metrics: dict = field(default_factory=dict)
    stderr: dict = field(default_factory=dict)  # standard errors of the means, from the episode records
    episode_ids: frozenset | None = None
    episodes: int = 0
    expected: int | None = None
    note: str = ""
    info: dict = field(default_factory=dict)
    records: list[dict] = field(default_factory=list, repr=False)  # the finished episodes' records, as read

    @property
    def group(self) -> tuple:
        """Column group: the ratio, or the explicit kept-token count when `keep` was set."""
        return ("keep", self.keep) if self.keep is not None else ("ratio", self.ratio)

    @property
    def label(self) -> str:
        return f"{self.method} {group_label(self.group)} ({self.folder})"


@dataclass
class Collection:
    runs: list[Run]  # one per (dataset, method, column group); missing ones included
    warnings: list[str]
    root: Path = Path()  # the folder that holds every run folder


def group_label(group: tuple) -> str:
    kind, value = group
    return f"keep {value}" if kind == "keep" else f"ratio {value:g}"


def _group_order(group: tuple) -> tuple:
    kind, value = group
    return (0, value) if kind == "ratio" else (1, -value)


def method_order(method: str) -> tuple:
    return (PAPER_ORDER.index(method), "") if method in PAPER_ORDER else (len(PAPER_ORDER), method)


def display_name(method: str) -> str:
    return DISPLAY.get(method, method)


def episode_files(folder: Path) -> list[Path]:
    """`episodes.jsonl` (if present) and any shards `episodes.<name>.jsonl` (workers, torchrun ranks)."""
    merged = folder / "episodes.jsonl"
    return ([merged] if merged.exists() else []) + shards_of(folder)


def read_episodes(folder: Path, warnings: list[str]) -> list[dict]:
    """Episode records of a run folder, read-only: `episodes.jsonl` first, then any shards
    (`episodes.<name>.jsonl`, an unmerged parallel or distributed run), one record per episode id. A truncated
    last line (an interrupted write) is skipped with a warning."""
    records, seen = [], set()
    for path in episode_files(folder):
        found, truncated = read_jsonl(path)
        if truncated is not None:
            warnings.append(f"{path}: skipping a truncated last line (an interrupted write)")
        for rec in found:
            key = str(rec.get("episode_id"))
            if key not in seen:
                seen.add(key)
                records.append(rec)
    return records


def read_yaml(path: Path) -> dict:
    """The mapping in a YAML file; {} when it is missing or holds something else."""
    if not path.exists():
        return {}
    data = yaml.safe_load(path.read_text())
    return data if isinstance(data, dict) else {}


def _expected_episodes(cfg: dict) -> int | None:
    counts = [cfg.get("limit"), (cfg.get("dataset") or {}).get("count")]
    counts = [int(c) for c in counts if isinstance(c, int) and not isinstance(c, bool)]
    return min(counts) if counts else None


def load_run(folder: str | Path, warnings: list[str]) -> Run:
    """Read one run folder (see the module docstring for the statuses)."""
    folder = Path(folder)
    cfg = read_yaml(folder / "config.yaml")
    summary_path, failed_path = folder / "summary.json", folder / "failed.txt"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    match = FOLDER_RE.match(folder.name)
    method = (cfg.get("pruner") or {}).get("name") or (summary or {}).get("pruner") or (match and match["method"])
    ratio = cfg.get("ratio", (summary or {}).get("ratio", match and float(match["ratio"])))
    if method is None or ratio is None:
        raise ValueError(
            f"{folder}: cannot tell the method and ratio (no config.yaml, no summary.json, "
            f"and the folder name is not <pruner>_r<ratio>)"
        )
    dataset = (cfg.get("dataset") or {}).get("name") or (summary or {}).get("dataset") or "unknown"
    run = Run(folder, str(method), float(ratio), str(dataset), cfg.get("keep"), expected=_expected_episodes(cfg))
    records = run.records = read_episodes(folder, warnings)
    run.episodes = len(records)
    if records:
        run.episode_ids = frozenset(str(r["episode_id"]) for r in records)
        run.stderr = standard_errors(records)
    later = [f for f in (summary_path, *episode_files(folder)) if f.exists()]  # written after a failure: resumed
    failed = failed_path.exists() and all(failed_path.stat().st_mtime >= f.stat().st_mtime for f in later)
    of = f" of {run.expected}" if run.expected else ""
    if failed:
        lines = [x for x in failed_path.read_text(errors="replace").splitlines() if x.strip()]
        run.status = "failed"
        run.note = f"failed after {run.episodes}{of} episodes: {lines[-1] if lines else 'no message'}"
        warnings.append(f"{run.label}: {run.note} (see {failed_path}); listed as missing")
        return run
    if summary is not None and summary.get("episodes") and (not records or summary["episodes"] == len(records)):
        run.status, run.metrics = "complete", summary
        run.episodes = int(summary.get("episodes", run.episodes))
        run.info = {k: summary[k] for k in ("git_commit", "device") if k in summary}
        return run
    if records:
        run.status, run.metrics = "partial", aggregate(records)
        stale = f"summary.json counts {summary.get('episodes')} episodes, " if summary is not None else ""
        run.note = f"partial: {stale}means over {run.episodes}{of} finished episodes"
        warnings.append(f"{run.label}: {run.note}")
        return run
    run.note = "no finished episodes"
    warnings.append(f"{run.label}: no finished episodes; listed as missing")
    return run


def find_run_folders(path: Path) -> list[Path]:
    """`path` itself if it is a run folder, else every run folder below it (Hydra's `.hydra` skipped)."""
    if any((path / f).exists() for f in RUN_FILES) or any(path.glob(SHARDS)):
        return [path]
    found = set()
    for name in (*RUN_FILES, SHARDS):
        found.update(p.parent for p in path.rglob(name) if ".hydra" not in p.relative_to(path).parts)
    return sorted(found)


def sweep_cells(multirun_yaml: Path) -> list[tuple[str, str, float, int | None]]:
    """(dataset, method, ratio, keep) of every job a Hydra sweep's `multirun.yaml` launched; [] when
    its overrides use sweep functions this reader does not expand."""
    cfg = read_yaml(multirun_yaml)
    task = ((cfg.get("hydra") or {}).get("overrides") or {}).get("task") or []
    values = {
        "pruner": [str((cfg.get("pruner") or {}).get("name"))],
        "ratio": [str(cfg.get("ratio"))],
        "dataset": [str((cfg.get("dataset") or {}).get("name"))],
    }
    for item in task:
        key, _, value = str(item).partition("=")
        if key in values:
            if "(" in value or "[" in value:
                return []
            values[key] = value.split(",")
    keep = cfg.get("keep")
    try:
        ratios = [float(r) for r in values["ratio"]]
    except ValueError:
        return []
    return [(d, p, r, keep) for d in values["dataset"] for p in values["pruner"] for r in ratios]


def best_unpruned(runs: list[Run]) -> Run | None:
    """The usable unpruned run to show (and pair with) under every ratio: complete first, then the most episodes."""
    refs = [r for r in runs if r.method == REFERENCE and r.status in USABLE]
    return max(refs, key=lambda r: (r.status == "complete", r.episodes)) if refs else None


def _preference(run: Run) -> tuple:
    """Which of two runs of the same cell to show: complete over partial over the rest, then more episodes."""
    return (run.status == "complete", run.status == "partial", run.episodes)


def collect(paths: list[str | Path]) -> Collection:
    """Every run under `paths`, one per (dataset, method, group), plus the sweep jobs with no folder."""
    warnings: list[str] = []
    folders, sweeps = [], []
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"no such run folder or multirun folder: {p}")
        found = find_run_folders(p)
        if not found:
            raise FileNotFoundError(f"{p}: no run folders below it (expected <pruner>_r<ratio>/ with {RUN_FILES})")
        folders += found
        sweeps += sorted(p.rglob("multirun.yaml"))
    chosen: dict[tuple, Run] = {}
    for folder in dict.fromkeys(f.resolve() for f in folders):
        run = load_run(folder, warnings)
        key = (run.dataset, run.method, run.group)
        if key in chosen:
            old = chosen[key]
            keep, drop = (run, old) if _preference(run) > _preference(old) else (old, run)
            warnings.append(
                f"two runs of {run.method} {group_label(run.group)}: using {keep.folder}, not {drop.folder}"
            )
            run = keep
        chosen[key] = run
    for sweep in dict.fromkeys(sweeps):
        for dataset, method, ratio, keep in sweep_cells(sweep):
            run = Run(sweep.parent, method, ratio, dataset, keep, note="no run folder (the job never started)")
            if (dataset, method, run.group) not in chosen:
                warnings.append(f"{method} {group_label(run.group)} ({dataset}): no run folder in {sweep.parent}")
                chosen[(dataset, method, run.group)] = run
    runs = sorted(chosen.values(), key=lambda r: (r.dataset, method_order(r.method), _group_order(r.group)))
    warnings += episode_set_warnings(runs)
    root = Path(os.path.commonpath([str(f.parent) for f in folders]))
    return Collection(runs, warnings, root.resolve())


def episode_set_warnings(runs: list[Run]) -> list[str]:
    """One warning per dataset whose usable runs did not all evaluate the same episodes."""
    out = []
    for dataset in sorted({r.dataset for r in runs}):
        usable = [r for r in runs if r.dataset == dataset and r.status in USABLE and r.episode_ids is not None]
        sets = {r.episode_ids for r in usable}
        if len(sets) > 1:
            common = frozenset.intersection(*sets)
            counts = ", ".join(f"{r.method} {group_label(r.group)}: {r.episodes}" for r in usable)
            out.append(
                f"{dataset}: runs cover different episode sets ({counts}); {len(common)} episodes are common to all"
            )
    return out


def episode_summary(runs: list[Run]) -> str:
    """How many episodes each usable run of one dataset has, compactly when they agree."""
    usable = [r for r in runs if r.status in USABLE]
    if not usable:
        return "no usable runs"
    sets = {r.episode_ids for r in usable}
    if len(sets) == 1 and len({r.episodes for r in usable}) == 1:
        same = "the same " if None not in sets else ""
        return f"all {len(usable)} runs: {same}{usable[0].episodes} episodes"
    return "; ".join(f"{display_name(r.method)} {group_label(r.group)}: {r.episodes}" for r in usable)


@dataclass
class Table:
    """One dataset's Table I: `cells[(method, group)]` is the run shown there (or None)."""

    dataset: str
    methods: list[str]
    groups: list[tuple]
    cells: dict
    bold: set  # (method, group, metric)
    notes: list[str]


def build_tables(collection: Collection) -> list[Table]:
    tables = []
    for dataset in sorted({r.dataset for r in collection.runs}):
        runs = [r for r in collection.runs if r.dataset == dataset]
        methods = sorted({r.method for r in runs}, key=method_order)
        groups = sorted({r.group for r in runs if r.method != REFERENCE}, key=_group_order)
        groups = groups or sorted({r.group for r in runs}, key=_group_order)
        by_key = {(r.method, r.group): r for r in runs}
        cells = {(m, g): by_key.get((m, g)) for m in methods for g in groups}
        notes = []
        best = best_unpruned(runs)
        if best is not None:  # the unpruned model ignores the ratio: fill groups without their own run
            filled = [g for g in groups if cells[(REFERENCE, g)] is None or cells[(REFERENCE, g)].status not in USABLE]
            for g in filled:
                cells[(REFERENCE, g)] = best
            if filled:
                where = ", ".join(group_label(g) for g in filled)
                notes.append(f"Unpruned: the ratio does not apply; {best.folder.name} is shown under {where}.")
        bold = set()
        for g in groups:
            for name, key in METRICS.items():
                values = {
                    m: round(float(cells[(m, g)].metrics[key]), 2)
                    for m in methods
                    if m != REFERENCE
                    and cells[(m, g)] is not None
                    and cells[(m, g)].status == "complete"
                    and key in cells[(m, g)].metrics
                }
                if values:
                    best = min(values.values()) if name in LOWER_IS_BETTER else max(values.values())
                    bold.update((m, g, name) for m, v in values.items() if v == best)
        partial = [r for r in runs if r.status == "partial"]
        if partial:
            notes.append(
                "* = partial run (means over its finished episodes; not ranked): "
                + "; ".join(f"{display_name(r.method)} {group_label(r.group)}: {r.note}" for r in partial)
            )
        missing = [r for r in runs if r.status not in USABLE]
        if missing:
            notes.append(
                "– = missing: "
                + "; ".join(f"{display_name(r.method)} {group_label(r.group)}: {r.note} ({r.folder})" for r in missing)
            )
        notes.append(f"Episodes: {episode_summary(runs)}.")
        tables.append(Table(dataset, methods, groups, cells, bold, notes))
    return tables


def _cell(
    table: Table, method: str, group: tuple, metric: str, bold: str, star: str, dash: str, pm: str | None = None
) -> str:
    """One value (bold if best, starred if partial), with ` <pm> <standard error>` when `pm` is given."""
    run = table.cells[(method, group)]
    if run is None or run.status not in USABLE or METRICS[metric] not in run.metrics:
        return dash
    text = f"{float(run.metrics[METRICS[metric]]):.2f}"
    if (method, group, metric) in table.bold:
        text = bold.format(text)
    se = run.stderr.get(METRICS[metric])
    if pm is not None and se is not None:
        text += f" {pm} {se:.2f}"
    return text + (star if run.status == "partial" else "")


def to_markdown(tables: list[Table], warnings: list[str], stderr: bool = False) -> str:
    """The tables as Markdown (`stderr`: every value `± its standard error`)."""
    out = []
    for t in tables:
        head = ["Method"] + [f"{group_label(g)} {m}" for g in t.groups for m in METRICS]
        rows = [
            [display_name(m)]
            + [
                _cell(t, m, g, name, "**{}**", "\\*", "–", "±" if stderr else None)
                for g in t.groups
                for name in METRICS
            ]
            for m in t.methods
        ]
        out += [f"## Table I: {t.dataset}", "", *markdown_table(head, rows, right_from=1)]
        units = ", ".join(f"{k} ({v})" for k, v in UNITS.items())
        se = " Values ± standard error of the mean over episodes." if stderr else ""
        out += ["", f"{units}; NE lower is better, the rest higher; bold: best complete pruned run per column.{se}", ""]
        out += ["- " + ("\\" + n if n.startswith("*") else n) for n in t.notes]
        out.append("")
    if warnings:
        out += ["## Warnings", ""] + [f"- {w}" for w in warnings] + [""]
    return "\n".join(out)


def _tex(text: str) -> str:
    return text.replace("\\", "\\textbackslash{}").replace("_", "\\_").replace("%", "\\%").replace("&", "\\&")


def to_latex(tables: list[Table], stderr: bool = False) -> str:
    """The tables as LaTeX tabulars (`stderr`: every value `$\\pm$ its standard error`)."""
    out = []
    for t in tables:
        n = len(METRICS)
        arrows = {k: "$\\downarrow$" if k in LOWER_IS_BETTER else "$\\uparrow$" for k in METRICS}
        names = [f"{k} (\\%) {arrows[k]}" if UNITS[k] == "%" else f"{k} {arrows[k]}" for k in METRICS]
        spans = [
            f"\\multicolumn{{{n}}}{{c{'|' if i < len(t.groups) - 1 else ''}}}{{{_tex(group_label(g))}}}"
            for i, g in enumerate(t.groups)
        ]
        out += [
            f"% Table I: {_tex(t.dataset)} (tools/collect.py); needs \\usepackage{{booktabs}}",
            "\\begin{tabular}{l|" + "|".join(["c" * n] * len(t.groups)) + "}",
            "\\toprule",
            " & " + " & ".join(spans) + " \\\\",
            "Methods & " + " & ".join(names * len(t.groups)) + " \\\\",
            "\\midrule",
        ]
        for m in t.methods:
            pm = "$\\pm$" if stderr else None
            cells = [_cell(t, m, g, name, "\\textbf{{{}}}", "$^{*}$", "--", pm) for g in t.groups for name in METRICS]
            out.append(_tex(display_name(m)) + " & " + " & ".join(cells) + " \\\\")
            if m == REFERENCE:
                out.append("\\midrule")
        out += ["\\bottomrule", "\\end{tabular}", ""]
    return "\n".join(out)


def csv_rows(collection: Collection) -> list[dict]:
    """Long format: one row per run and metric; missing runs with an empty value; `run_dir` relative to the
    folder that holds all the runs."""
    rows = []
    for r in collection.runs:
        for name, key in METRICS.items():
            value = r.metrics.get(key) if r.status in USABLE else None
            se = r.stderr.get(key) if r.status in USABLE else None
            rows.append(
                {
                    "dataset": r.dataset,
                    "method": r.method,
                    "ratio": r.ratio,
                    "keep": r.keep if r.keep is not None else "",
                    "metric": name,
                    "value": "" if value is None else float(value),
                    "stderr": "" if se is None else float(se),
                    "status": r.status,
                    "episodes": r.episodes,
                    "expected_episodes": r.expected if r.expected is not None else "",
                    "git_commit": r.info.get("git_commit", ""),
                    "device": r.info.get("device", ""),
                    "run_dir": os.path.relpath(r.folder, collection.root),
                }
            )
    return rows


PAIRED_FIELDS = ("dataset", "method", "reference", "ratio", "keep", "metric", "difference", "stderr", "episodes")


def paired_differences(collection: Collection, reference: str) -> list[dict]:
    """`method - reference` per dataset, column group and metric over the episodes both usable runs
    finished (matched by `episode_id`): the mean per-episode difference (rates x100, as in the tables)
    and its paired standard error (sample s.d. of the differences / sqrt(n)). The unpruned reference
    `none` pairs with every group through the run Table I shows (`best_unpruned`); other references with their own
    group only. One row per metric of each usable run that has a partner; none for `reference` itself."""
    rows = []
    for dataset in sorted({r.dataset for r in collection.runs}):
        runs = [r for r in collection.runs if r.dataset == dataset and r.status in USABLE]
        refs = {r.group: r for r in runs if r.method == reference}
        unpruned = best_unpruned(runs)
        for run in runs:
            partner = unpruned if reference == REFERENCE else refs.get(run.group)
            if run.method in (reference, REFERENCE) or partner is None:
                continue
            theirs = {rec["episode_id"]: rec for rec in partner.records}
            pairs = [(rec, theirs[rec["episode_id"]]) for rec in run.records if rec["episode_id"] in theirs]
            diffs = [{key: float(a[key]) - float(b[key]) for key in METRICS.values()} for a, b in pairs]
            means, ses = aggregate(diffs), standard_errors(diffs)
            for name, key in METRICS.items():
                rows.append(
                    {
                        "dataset": dataset,
                        "method": run.method,
                        "reference": reference,
                        "ratio": run.ratio,
                        "keep": run.keep if run.keep is not None else "",
                        "metric": name,
                        "difference": means.get(key, ""),
                        "stderr": ses.get(key, ""),
                        "episodes": len(pairs),
                    }
                )
    return rows


def paired_markdown(rows: list[dict], reference: str) -> str:
    """The paired differences as one Markdown table per dataset: rows methods, columns group x metric."""
    out = []
    for dataset in sorted({r["dataset"] for r in rows}):
        mine = [r for r in rows if r["dataset"] == dataset]
        cell = {
            (r["method"], ("keep", r["keep"]) if r["keep"] != "" else ("ratio", r["ratio"]), r["metric"]): r
            for r in mine
        }
        groups = sorted({g for _, g, _ in cell}, key=_group_order)
        methods = sorted({m for m, _, _ in cell}, key=method_order)
        head = ["Method"] + [f"{group_label(g)} {m}" for g in groups for m in METRICS]
        out += [f"## Paired differences to {display_name(reference)}: {dataset}", ""]
        rows = []
        for m in methods:
            row = [display_name(m)]
            for g in groups:
                for name in METRICS:
                    r = cell.get((m, g, name))
                    ok = r is not None and r["difference"] != "" and r["stderr"] != ""
                    row.append(f"{r['difference']:+.2f} ± {r['stderr']:.2f}" if ok else "–")
            rows.append(row)
        out += markdown_table(head, rows, right_from=1)
        counts = sorted({r["episodes"] for r in mine})
        both = ", ".join(map(str, counts))
        out += [
            "",
            f"Method minus {display_name(reference)} on the episodes both runs finished ({both}), ± the paired"
            " standard error; units as in Table I.",
            "",
        ]
    return "\n".join(out) if out else f"No runs pair with {reference}.\n"


def write_outputs(collection: Collection, out: str | Path, stderr: bool = False) -> dict[str, Path]:
    """Write `table1.md`, `table1.tex` (with standard errors if `stderr`) and `table1.csv` (always
    with a `stderr` column) to `out`; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tables = build_tables(collection)
    paths = {"md": out / "table1.md", "tex": out / "table1.tex", "csv": out / "table1.csv"}
    paths["md"].write_text(to_markdown(tables, collection.warnings, stderr))
    paths["tex"].write_text(to_latex(tables, stderr))
    with open(paths["csv"], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(csv_rows(collection))
    return paths


def write_paired(collection: Collection, reference: str, out: str | Path) -> dict[str, Path]:
    """`paired_<reference>.md` and `.csv` in `out`: each method minus `reference` on the same episodes."""
    out, rows = Path(out), paired_differences(collection, reference)
    paths = {
        f"paired_{reference}.md": out / f"paired_{reference}.md",
        f"paired_{reference}.csv": out / f"paired_{reference}.csv",
    }
    paths[f"paired_{reference}.md"].write_text(paired_markdown(rows, reference))
    with open(paths[f"paired_{reference}.csv"], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=PAIRED_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return paths

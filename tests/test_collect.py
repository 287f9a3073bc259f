"""tools/collect.py: Table I from fake run folders with known numbers."""

import csv
import json
import os
from pathlib import Path

import pytest
import yaml
from scripts import run_script

from eval.analysis import tables as collect
from eval.metrics import aggregate


def record(i, success, spl, os_, ne, ndtw):
    return {
        "episode_id": f"ep{i}",
        "success": float(success),
        "spl": spl,
        "oracle_success": float(os_),
        "navigation_error": ne,
        "ndtw": ndtw,
        "latency_ms": [1.0],
    }


def make_run(root, method, ratio, records, summary=True, failed=None, dataset="miniworld_r2r", limit=None):
    folder = Path(root) / f"{method}_r{ratio}"
    folder.mkdir(parents=True)
    cfg = {"pruner": {"name": method}, "dataset": {"name": dataset, "count": 30}, "ratio": ratio, "keep": None}
    cfg["limit"] = limit
    (folder / "config.yaml").write_text(yaml.safe_dump(cfg))
    (folder / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    if summary:
        body = {**aggregate(records), "pruner": method, "ratio": ratio, "dataset": dataset, "git_commit": "abc"}
        (folder / "summary.json").write_text(json.dumps(body))
    if failed:
        (folder / "failed.txt").write_text(f"Traceback (most recent call last):\n  ...\n{failed}\n")
    return folder


def two(a, b):
    """Two episodes with the given (success, spl, os, ne, ndtw) rows."""
    return [record(0, *a), record(1, *b)]


@pytest.fixture
def sweep(tmp_path):
    make_run(tmp_path, "none", 0.9, two((1, 0.8, 1, 1.0, 0.9), (1, 0.6, 1, 2.0, 0.7)))  # SR 100 SPL 70
    make_run(tmp_path, "ours", 0.9, two((1, 0.5, 1, 2.0, 0.6), (0, 0.0, 1, 5.0, 0.4)))  # SR 50 SPL 25 NE 3.5
    make_run(tmp_path, "divprune", 0.9, two((0, 0.0, 1, 4.0, 0.5), (0, 0.0, 0, 6.0, 0.3)))  # NE 5.0
    make_run(tmp_path, "vispruner", 0.9, two((1, 0.3, 1, 1.0, 0.8), (0, 0.0, 1, 6.0, 0.2)))  # SPL 15 NE 3.5
    make_run(tmp_path, "ours", 0.7, two((1, 0.9, 1, 1.0, 0.9), (1, 0.9, 1, 1.0, 0.9)))
    make_run(tmp_path, "random", 0.7, two((1, 0.9, 1, 1.0, 0.9), (0, 0.0, 0, 9.0, 0.1)))
    return tmp_path


def md_row(md, name):
    return [
        c.strip() for c in next(line for line in md.splitlines() if line.startswith(f"| {name} |")).split("|")[1:-1]
    ]


def test_table_values_order_and_bold(sweep):
    col = collect.collect([sweep])
    assert not col.warnings
    (table,) = collect.build_tables(col)
    assert table.methods == ["none", "divprune", "vispruner", "ours", "random"]
    assert table.groups == [("ratio", 0.7), ("ratio", 0.9)]
    md = collect.to_markdown([table], col.warnings)
    rows = [line.split("|")[1].strip() for line in md.splitlines() if line.startswith("| ") and "---" not in line]
    assert rows == ["Method", "Unpruned", "DivPrune", "VisPruner", "Ours", "Random"]
    # columns: ratio 0.7 SR SPL OS NE nDTW, then ratio 0.9 SR SPL OS NE nDTW
    assert md_row(md, "Ours")[6:] == ["**50.00**", "**25.00**", "**100.00**", "**3.50**", "**50.00**"]
    assert md_row(md, "VisPruner")[6:] == ["**50.00**", "15.00", "**100.00**", "**3.50**", "**50.00**"]  # ties
    assert md_row(md, "DivPrune")[6:] == ["0.00", "0.00", "50.00", "5.00", "40.00"]
    assert md_row(md, "DivPrune")[1:6] == ["–"] * 5
    assert md_row(md, "Ours")[1:6] == ["**100.00**", "**90.00**", "**100.00**", "**1.00**", "**90.00**"]
    assert md_row(md, "Random")[1:6] == ["50.00", "45.00", "50.00", "5.00", "50.00"]
    # the unpruned reference is never bold and fills the ratio group it has no run of
    assert md_row(md, "Unpruned")[1:] == ["100.00", "70.00", "100.00", "1.50", "80.00"] * 2
    assert "none_r0.9 is shown under ratio 0.7" in md
    assert "Episodes: all 6 runs: the same 2 episodes." in md


def test_latex_and_csv(sweep, tmp_path):
    paths = collect.write_outputs(collect.collect([sweep]), tmp_path / "out")
    tex = paths["tex"].read_text()
    assert "\\begin{tabular}{l|ccccc|ccccc}" in tex and tex.rstrip().endswith("\\end{tabular}")
    assert "\\multicolumn{5}{c|}{ratio 0.7} & \\multicolumn{5}{c}{ratio 0.9}" in tex
    ours = next(line for line in tex.splitlines() if line.startswith("Ours &"))
    assert ours.split(" & ")[6:] == ["\\textbf{50.00}", "\\textbf{25.00}", "\\textbf{100.00}", "\\textbf{3.50}"] + [
        "\\textbf{50.00} \\\\"
    ]
    assert "Unpruned & 100.00 & 70.00" in tex
    with open(paths["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 * 5
    spl = {(r["method"], float(r["ratio"])): float(r["value"]) for r in rows if r["metric"] == "SPL"}
    assert spl == {
        ("none", 0.9): 70.0,
        ("ours", 0.9): 25.0,
        ("divprune", 0.9): 0.0,
        ("vispruner", 0.9): 15.0,
        ("ours", 0.7): 90.0,
        ("random", 0.7): 45.0,
    }
    ne = next(r for r in rows if r["method"] == "ours" and r["ratio"] == "0.9" and r["metric"] == "NE")
    assert float(ne["value"]) == 3.5 and ne["status"] == "complete" and ne["episodes"] == "2"
    assert ne["git_commit"] == "abc" and ne["expected_episodes"] == "30"


def test_standard_errors_in_csv_and_on_request_in_the_tables(sweep, tmp_path):
    col = collect.collect([sweep])
    paths = collect.write_outputs(col, tmp_path / "plain")
    assert "±" not in paths["md"].read_text() and "\\pm" not in paths["tex"].read_text()
    with open(paths["csv"]) as f:
        rows = {(r["method"], r["ratio"], r["metric"]): r["stderr"] for r in csv.DictReader(f)}
    # ours at 0.9: SR 1, 0 -> sd 0.7071 x 100 / sqrt 2 = 50; NE 2, 5 -> sd 2.1213 / sqrt 2 = 1.5
    assert float(rows[("ours", "0.9", "SR")]) == pytest.approx(50.0)
    assert float(rows[("ours", "0.9", "NE")]) == pytest.approx(1.5)
    assert float(rows[("ours", "0.7", "SPL")]) == 0.0
    paths = collect.write_outputs(col, tmp_path / "se", stderr=True)
    md = paths["md"].read_text()
    assert md_row(md, "Ours")[6:8] == ["**50.00** ± 50.00", "**25.00** ± 25.00"]
    assert "Values ± standard error" in md
    assert "\\textbf{50.00} $\\pm$ 50.00" in paths["tex"].read_text()
    one = make_run(tmp_path / "one", "ours", 0.8, [record(0, 1, 0.5, 1, 1.0, 0.5)])
    (run,) = collect.collect([one]).runs
    md = collect.to_markdown(collect.build_tables(collect.collect([one])), [], stderr=True)
    assert run.stderr == {} and md_row(md, "Ours")[1] == "**100.00**"  # one episode: no standard error


def test_partial_run_recomputed_marked_and_not_ranked(sweep):
    make_run(sweep, "sparsevlm", 0.9, two((1, 0.9, 1, 0.5, 0.9), (1, 0.9, 1, 0.5, 0.9)), summary=False)
    col = collect.collect([sweep])
    run = next(r for r in col.runs if r.method == "sparsevlm")
    assert run.status == "partial" and run.metrics["success"] == 100.0 and run.metrics["spl"] == 90.0
    assert any("sparsevlm ratio 0.9" in w and "partial" in w and "2 of 30" in w for w in col.warnings)
    md = collect.to_markdown(collect.build_tables(col), col.warnings)
    assert md_row(md, "SparseVLM")[6:] == ["100.00\\*", "90.00\\*", "100.00\\*", "0.50\\*", "90.00\\*"]
    assert md_row(md, "Ours")[6:8] == ["**50.00**", "**25.00**"]  # the partial run does not take the bold
    assert "- \\* = partial run" in md
    tex = collect.to_latex(collect.build_tables(col))
    assert "SparseVLM & --" in tex and "100.00$^{*}$" in tex


def test_stale_summary_is_partial(tmp_path):
    folder = make_run(tmp_path, "ours", 0.9, two((1, 1.0, 1, 1.0, 1.0), (0, 0.0, 0, 9.0, 0.0)))
    with open(folder / "episodes.jsonl", "a") as f:
        f.write(json.dumps(record(2, 1, 1.0, 1, 1.0, 1.0)) + "\n")
    col = collect.collect([folder])
    (run,) = col.runs
    assert run.status == "partial" and run.episodes == 3
    assert run.metrics["success"] == pytest.approx(200 / 3)
    assert any("summary.json counts 2 episodes" in w for w in col.warnings)


def test_failed_and_never_started_runs_are_missing(sweep):
    make_run(sweep, "sparsevlm", 0.9, two((1, 1, 1, 1, 1), (1, 1, 1, 1, 1))[:1], summary=False, failed="OOM: boom")
    (sweep / "multirun.yaml").write_text(
        yaml.safe_dump(
            {
                "hydra": {"overrides": {"task": ["pruner=ours,sparsevlm,fastv", "ratio=0.7,0.9", "limit=2"]}},
                "pruner": {"name": "ours"},
                "dataset": {"name": "miniworld_r2r"},
                "ratio": 0.9,
                "keep": None,
            }
        )
    )
    col = collect.collect([sweep])
    status = {(r.method, r.ratio): r.status for r in col.runs}
    assert status[("sparsevlm", 0.9)] == "failed"
    assert status[("sparsevlm", 0.7)] == status[("fastv", 0.7)] == status[("fastv", 0.9)] == "missing"
    assert any("failed after 1 of 30 episodes: OOM: boom" in w for w in col.warnings)
    assert any(w.startswith("fastv ratio 0.9 (miniworld_r2r): no run folder") for w in col.warnings)
    md = collect.to_markdown(collect.build_tables(col), col.warnings)
    assert md_row(md, "SparseVLM")[1:] == ["–"] * 10
    assert md_row(md, "FastV")[1:] == ["–"] * 10
    assert "## Warnings" in md
    rows = collect.csv_rows(col)
    failed = [r for r in rows if r["method"] == "sparsevlm" and r["ratio"] == 0.9]
    assert [r["value"] for r in failed] == [""] * 5 and failed[0]["status"] == "failed"
    assert {r["run_dir"] for r in failed} == {"sparsevlm_r0.9"}  # relative to the sweep folder, not this machine's path


def test_resumed_after_failure_and_empty_summary(tmp_path):
    folder = make_run(tmp_path, "ours", 0.9, [record(0, 1, 1.0, 1, 1.0, 1.0)], summary=False, failed="boom")
    os.utime(folder / "failed.txt", (1000, 1000))
    os.utime(folder / "episodes.jsonl", (2000, 2000))  # episodes appended after the failure: a resumed run
    (run,) = collect.collect([folder]).runs
    assert run.status == "partial" and run.metrics["success"] == 100.0
    os.utime(folder / "failed.txt", (3000, 3000))
    assert collect.collect([folder]).runs[0].status == "failed"
    empty = make_run(tmp_path, "divprune", 0.9, [])
    assert json.loads((empty / "summary.json").read_text()) == {
        "episodes": 0,
        "pruner": "divprune",
        "ratio": 0.9,
        "dataset": "miniworld_r2r",
        "git_commit": "abc",
    }
    col = collect.collect([empty])
    assert col.runs[0].status == "missing" and "no finished episodes" in col.warnings[0]


def test_different_episode_sets_warn(tmp_path):
    make_run(tmp_path, "none", 0.9, two((1, 1, 1, 1, 1), (1, 1, 1, 1, 1)))
    make_run(tmp_path, "ours", 0.9, [record(i, 1, 1, 1, 1, 1) for i in range(1, 4)])
    col = collect.collect([tmp_path])
    (warning,) = col.warnings
    assert warning == (
        "miniworld_r2r: runs cover different episode sets (none ratio 0.9: 2, ours ratio 0.9: 3); "
        "1 episodes are common to all"
    )
    md = collect.to_markdown(collect.build_tables(col), col.warnings)
    assert "Episodes: Unpruned ratio 0.9: 2; Ours ratio 0.9: 3." in md


def test_truncated_line_and_rank_shards_read_only(tmp_path):
    folder = make_run(tmp_path, "ours", 0.9, [record(0, 1, 1.0, 1, 1.0, 1.0)], summary=False)
    with open(folder / "episodes.jsonl", "a") as f:
        f.write('{"episode_id": "ep9", "succ')
    before = (folder / "episodes.jsonl").read_bytes()
    (folder / "episodes.rank1.jsonl").write_text(
        json.dumps(record(0, 1, 1.0, 1, 1.0, 1.0)) + "\n" + json.dumps(record(1, 0, 0.0, 0, 7.0, 0.0)) + "\n"
    )
    col = collect.collect([folder])
    (run,) = col.runs
    assert run.episode_ids == {"ep0", "ep1"} and run.metrics["navigation_error"] == 4.0
    assert any("truncated last line" in w for w in col.warnings)
    assert (folder / "episodes.jsonl").read_bytes() == before


def test_two_datasets_give_two_tables(tmp_path):
    make_run(tmp_path / "a", "ours", 0.9, two((1, 1, 1, 1, 1), (1, 1, 1, 1, 1)), dataset="r2r")
    make_run(tmp_path / "b", "ours", 0.9, two((0, 0, 0, 5, 0), (0, 0, 0, 5, 0)), dataset="rxr")
    tables = collect.build_tables(collect.collect([tmp_path]))
    assert [t.dataset for t in tables] == ["r2r", "rxr"]
    md = collect.to_markdown(tables, [])
    assert "## Table I: r2r" in md and "## Table I: rxr" in md


def test_cli_default_out_and_errors(sweep, tmp_path, capsys):
    run_script("collect", [str(sweep)])
    assert (sweep / "table1.md").exists() and (sweep / "table1.tex").exists() and (sweep / "table1.csv").exists()
    assert "| Ours |" in capsys.readouterr().out
    with pytest.raises(FileNotFoundError, match="no such run folder or multirun folder: .*nowhere"):
        collect.collect([tmp_path / "nowhere"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty: no run folders below it"):
        collect.collect([tmp_path / "empty"])


def test_paired_differences_on_shared_episodes(sweep, tmp_path, capsys):
    rows = collect.paired_differences(collect.collect([sweep]), "random")
    assert {(r["method"], r["ratio"]) for r in rows} == {("ours", 0.7)}  # random ran at 0.7 only
    by_metric = {r["metric"]: r for r in rows}
    # ours - random per episode: SR (0, 1) -> +50 ± 50 (s.d. 0.707 / sqrt 2, x100); NE (0, -8) -> -4 ± 4
    assert by_metric["SR"]["difference"] == pytest.approx(50.0) and by_metric["SR"]["stderr"] == pytest.approx(50.0)
    assert by_metric["NE"]["difference"] == pytest.approx(-4.0) and by_metric["NE"]["stderr"] == pytest.approx(4.0)
    assert all(r["episodes"] == 2 for r in rows)
    rows = collect.paired_differences(collect.collect([sweep]), "none")  # the unpruned run pairs with every ratio
    assert {(r["method"], r["ratio"]) for r in rows} == {(m, 0.9) for m in ("ours", "divprune", "vispruner")} | {
        ("ours", 0.7),
        ("random", 0.7),
    }
    sr = {(r["method"], r["ratio"]): r["difference"] for r in rows if r["metric"] == "SR"}
    assert sr[("ours", 0.9)] == pytest.approx(-50.0) and sr[("divprune", 0.9)] == pytest.approx(-100.0)
    run_script("collect", [str(sweep), "--out", str(tmp_path / "out"), "--paired", "random"])
    md = (tmp_path / "out" / "paired_random.md").read_text()
    assert "| Ours | +50.00 ± 50.00 |" in md and "(2)" in md
    with open(tmp_path / "out" / "paired_random.csv") as f:
        assert len(list(csv.DictReader(f))) == len(collect.METRICS)
    with pytest.raises(SystemExit):
        run_script("collect", [str(sweep), "--paired", "nope"])
    assert "--paired ['nope']: no usable runs of it; methods with runs: none, divprune, vispruner, ours" in (
        capsys.readouterr().err
    )

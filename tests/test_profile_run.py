"""The efficiency table app on the tiny preset (one interleaved repeat)."""

import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _profile(tmp_path, *overrides) -> list[dict]:
    """Run the app for one interleaved repeat of a 9-step rollout; the rows of its efficiency.csv."""
    if importlib.util.find_spec("miniworld") is None:  # not imported here: pyglet would look for a display
        pytest.skip("miniworld is not installed")
    cmd = [sys.executable, str(ROOT / "profiling" / "run.py"), *overrides]
    cmd += ["repeats=1", "warmup=0", "steps=9", f"out_dir={tmp_path}"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    if res.returncode and "EGL" in res.stderr:
        pytest.skip("MiniWorld cannot render here")
    assert res.returncode == 0, res.stderr[-2000:]
    return list(csv.DictReader(open(tmp_path / "efficiency.csv")))


@pytest.mark.slow
def test_efficiency_table_runs_and_writes_all_formats(tmp_path):
    rows = _profile(tmp_path, "pruners=[none,ours,fastv]")
    assert [r["method"] for r in rows] == ["none", "ours", "fastv"]
    none, ours = rows[0], rows[1]
    assert float(none["latency_vs_none"]) == 1.0 and float(ours["tflops"]) < float(none["tflops"])
    assert int(ours["prompt_tokens"]) < int(rows[2]["prompt_tokens"])  # fastv prunes inside the LLM
    assert float(ours["pruner_ms"]) > 0 and none["pruner_ms"] == "" and rows[2]["pruner_ms"] == ""
    for r in rows:
        assert float(r["prefill_ms"]) + float(r["decode_ms"]) <= float(r["latency_ms"]) and float(r["tflops"]) > 0
        assert float(r["ratio"]) == 0.9
    assert int(rows[2]["visual_tokens"]) == 9 * 729 and int(ours["visual_tokens"]) == 9 * 72
    assert (tmp_path / "efficiency.md").read_text().count("|") > 20 and (tmp_path / "efficiency.tex").is_file()


@pytest.mark.slow
def test_efficiency_table_of_a_checkpoint_uses_its_architecture(tmp_path):
    """`model.checkpoint=` profiles the trained weights (the shipped zoo agent: 12 x 12 patches, 1 memory
    frame), not the preset's random model (8 x 8 patches, 4 memory frames)."""
    rows = _profile(tmp_path, "model.checkpoint=zoo/streamvln_zoo_miniworld", "pruners=[none,ours]")
    assert [int(r["visual_tokens"]) for r in rows] == [2 * 144, 2 * 14]  # current + 1 memory frame
    assert "checkpoint=zoo/streamvln_zoo_miniworld" in (tmp_path / "efficiency.md").read_text()
    assert 0 < float(rows[1]["tflops"]) < float(rows[0]["tflops"])


def test_efficiency_markdown_keeps_small_tflops_readable(tmp_path):
    """A step of the embedded agent (~5e-4 TFLOPs) does not print as 0.000; a real one keeps 3 digits."""
    from profiling.run import write_tables

    row = dict(method="none", ratio=0.9, fps=34.0, latency_ms=29.4, p90_ms=32.2, prefill_ms=15.6, decode_ms=6.2)
    row |= dict(pruner_ms=None, visual_tokens=288, prompt_tokens=449, latency_vs_none=1.0, tflops_vs_none=1.0)
    md = write_tables([{**row, "tflops": 0.000551174656}, {**row, "tflops": 12.3456}], tmp_path, "h")
    lines = md.splitlines()
    assert "| 0.000551 |" in lines[-2] and "| 12.3 |" in lines[-1]

"""The embedded-benchmark throughput script: same steps for every method, parts add up, table values."""

import pytest
from rendering import skip_unless_miniworld_renders

from profiling.bench_eval import table


def test_table_reports_throughput_and_shares():
    stats = {"none": {"act": 3.0, "render": 1.0, "vision": 0.5, "pruner": 0.0, "llm": 2.0, "steps": 40, "episodes": 2}}
    row = table(stats).splitlines()[2]
    assert (
        row
        == "| none | 0.50 | 10.0 | 100.00 | 1.05 | 25.00 (25 %) | 12.50 (12 %) | 0.00 (0 %) | 50.00 (50 %) | 12.50 (12 %) |"
    )
    deferred = {**stats["none"], "act": 3.5, "render_in_act": 0.5, "rendered": 12}  # renders inside the agent's step
    row = table({"ours": deferred}).splitlines()[2]
    assert (
        row
        == "| ours | 0.44 | 8.9 | 112.50 | 0.30 | 37.50 (33 %) | 12.50 (11 %) | 0.00 (0 %) | 50.00 (44 %) | 12.50 (11 %) |"
    )


@pytest.mark.slow
def test_every_method_runs_the_same_steps_and_parts_fit_in_the_total():
    from profiling.bench_eval import run

    skip_unless_miniworld_renders()
    stats = run(
        "streamvln", "tiny", ["none", "ours"], 0.9, episodes=1, size=32, max_steps=4, frames=("eager", "deferred")
    )
    assert {t["steps"] for t in stats.values()} == {4} and len(stats) == 4
    for t in stats.values():
        assert t["episodes"] == 1 and t["vision"] + t["pruner"] + t["llm"] + t.get("render_in_act", 0) <= t["act"]
    assert stats["none, eager frames"]["rendered"] == 5  # the first frame and one a step
    assert 1 <= stats["none, deferred frames"]["rendered"] <= 5
    assert stats["none, eager frames"]["pruner"] < 1e-3 < stats["ours, eager frames"]["pruner"]

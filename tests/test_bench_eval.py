"""The embedded-benchmark throughput script: same steps for every method, parts add up, table values."""

import pytest
from rendering import skip_unless_miniworld_renders

from profiling.bench_eval import table


def test_table_reports_throughput_and_shares():
    stats = {"none": {"act": 3.0, "render": 1.0, "vision": 0.5, "pruner": 0.0, "llm": 2.0, "steps": 40, "episodes": 2}}
    row = table(stats).splitlines()[2]
    assert row == "| none | 0.50 | 10.0 | 100.0 | 25 % | 12 % | 0 % | 50 % | 12 % |"


@pytest.mark.slow
def test_every_method_runs_the_same_steps_and_parts_fit_in_the_total():
    from profiling.bench_eval import run

    skip_unless_miniworld_renders()
    stats = run("streamvln", "tiny", ["none", "ours"], 0.9, episodes=1, size=32, max_steps=4)
    assert stats["none"]["steps"] == stats["ours"]["steps"] == 4
    for t in stats.values():
        assert t["episodes"] == 1 and t["vision"] + t["pruner"] + t["llm"] <= t["act"]
    assert stats["none"]["pruner"] == 0.0 or stats["none"]["pruner"] < 1e-3
    assert stats["ours"]["pruner"] > 0.0

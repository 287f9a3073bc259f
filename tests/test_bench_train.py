"""The training-update benchmark: every exact setting computes the same loss; the table's ratios."""

import pytest
from rendering import skip_unless_miniworld_renders

from profiling.bench_train import ONE_PASS, table


def test_table_gives_each_settings_ratio_to_one_pass():
    stats = {"grouped (split 2)": {"seconds": 0.5, "loss": 1.25}, ONE_PASS: {"seconds": 1.0, "loss": 1.25}}
    assert table(stats).splitlines()[2:] == [
        "| grouped (split 2) | 0.500 | 0.50x | 1.2500 |",
        "| one pass (split inf) | 1.000 | 1.00x | 1.2500 |",
    ]


@pytest.mark.slow
def test_every_setting_trains_on_the_same_batches_to_the_same_loss():
    from profiling.bench_train import run

    skip_unless_miniworld_renders()
    stats = run(episodes=1, updates=2, image_size=56)
    grouped, *exact, no_memory_grad, one_frame = stats.values()
    assert len(exact) == 3 and grouped["loss"] > 0
    for s in exact:
        assert s["loss"] == pytest.approx(grouped["loss"], rel=1e-4) and s["seconds"] > 0
    assert no_memory_grad["loss"] == pytest.approx(grouped["loss"], rel=0.05) and no_memory_grad["seconds"] > 0
    assert one_frame["loss"] != pytest.approx(grouped["loss"], rel=1e-4)  # it sees fewer frames
    assert one_frame["loss"] == pytest.approx(grouped["loss"], rel=0.2) and one_frame["seconds"] > 0

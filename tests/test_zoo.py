"""The shipped model-zoo agent loads through `from_pretrained` and navigates as recorded."""

from pathlib import Path

import pytest
from rendering import skip_unless_miniworld_renders

from models.streamvln import StreamVLN

ZOO = Path(__file__).resolve().parents[1] / "zoo" / "streamvln_zoo_miniworld"


@pytest.mark.slow
def test_the_zoo_agent_loads_with_its_preset_shapes_and_reaches_recorded_goals():
    from eval.envs.miniworld import MiniWorldVLN, load_miniworld
    from eval.loop import run_episode

    model = StreamVLN.from_pretrained(str(ZOO), dtype="float32")
    assert (model.grid, model.window_size, model.num_history, model.spatial_pool) == (12, 4, 1, "none")
    assert (model.vision.window, model.keep_positions, model.vision.config.image_size) == (1, True, 168)
    assert (model.vision.config.hidden_size, model.vision.config.num_hidden_layers) == (128, 2)
    skip_unless_miniworld_renders()
    env = MiniWorldVLN(image_size=168, success_distance=1.0, max_steps=120)
    episodes = load_miniworld("val_unseen", 4, "goal")
    records = [run_episode(model, env, e) for e in episodes]
    assert sum(r["success"] for r in records) >= 2  # episodes 0 and 3 here; random weights reach none

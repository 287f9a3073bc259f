"""Backends declare every attribute an episode owns (`EPISODE_STATE`): servers swap exactly those."""

import numpy as np
import pytest

from models import build_backend
from pruners import build_pruner


@pytest.mark.parametrize("backend", ["streamvln", "navila"])
@pytest.mark.parametrize("pruner", ["none", "ours", "fastv"])
def test_an_episode_changes_only_its_declared_attributes(backend, pruner):
    m = build_backend(backend, preset="tiny", pruner=build_pruner(pruner, ratio=0.9), max_new_tokens=2)
    m.stop_ids = set()  # keep the random model acting instead of stopping at once
    before = {k: id(v) for k, v in m.__dict__.items()}
    m.reset("go to the red box and stop.")
    rng = np.random.default_rng(0)
    for _ in range(6):
        m.act(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    changed = {k for k, v in m.__dict__.items() if before.get(k) != id(v)} - set(m.MODEL_CACHES)
    assert changed <= set(m.EPISODE_STATE), f"undeclared per-episode attributes: {changed - set(m.EPISODE_STATE)}"
    assert {"queue", "last_call"} <= changed

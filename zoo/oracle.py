"""The goal-object oracle of the embedded benchmark: which patches the goal object covers (the pixel change
when it is removed from the scene), a pruner that keeps those first, and the goal object of an episode."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import torch

from eval.envs.miniworld import Landmark, MiniWorldVLN, goal_point
from models.streamvln import StreamVLN
from pruners import Pruner, Selection, TokenBatch
from pruners.random import random_scores


def patch_change(with_goal: np.ndarray, without: np.ndarray, grid: int) -> np.ndarray:
    """Summed absolute pixel change per patch of a `grid x grid` split (row-major), `(grid * grid,)`."""
    diff = np.abs(with_goal.astype(np.int32) - without.astype(np.int32)).sum(-1)  # (H, W)
    h, w = diff.shape
    if h % grid or w % grid:
        raise ValueError(f"frame {h}x{w} does not split into a {grid}x{grid} patch grid")
    return diff.reshape(grid, h // grid, grid, w // grid).sum(axis=(1, 3)).reshape(-1).astype(np.float64)


def goal_first(change: np.ndarray, k: int, fill: np.ndarray) -> np.ndarray:
    """The `k` patches to keep, ascending: those the goal object covers (`change` > 0), most changed
    first (ties to the lower index), then the others by descending `fill` score."""
    order = np.lexsort((np.arange(change.shape[0]), -np.asarray(fill, dtype=np.float64), -change))
    return np.sort(order[:k])


class OraclePruner(Pruner):
    """Keeps, in every frame, the `k` patches of `goal_first`: the goal object's patches, then the
    others in the order of the `random` pruner with the same seed; `frames` (current index, history
    indices) is set by the driver per call."""

    name = "oracle"

    def __init__(self, changes: list[np.ndarray], **kwargs):
        super().__init__(**kwargs)
        self.changes, self.frames = changes, (0, [])

    def _top(self, frame: int, features: torch.Tensor, k: int) -> torch.Tensor:
        fill = random_scores(features[None], self.seed)[0].cpu().numpy()  # (N,)
        return torch.as_tensor(goal_first(self.changes[frame], k, fill), device=features.device)

    def _select(self, batch: TokenBatch) -> Selection:
        n = batch.features.shape[1]
        k = self.keep_for(n)
        current, history = self.frames
        cur = self._top(current, batch.features[0], k)[None]
        hist = None
        if batch.history is not None:
            hist = torch.cat([self._top(f, batch.history[0, i], k) + i * n for i, f in enumerate(history)])[None]
        return Selection(current=cur, history=hist)


@contextmanager
def frame_indices(model: StreamVLN, oracle: OraclePruner):
    """While open, every call of `model` first tells `oracle` its frames (`OraclePruner.frames`)."""
    calls = model.visual_tokens

    def visual_tokens(current, history):
        oracle.frames = (current, history)
        return calls(current, history)

    model.visual_tokens = visual_tokens
    try:
        yield oracle
    finally:
        del model.visual_tokens  # the class's method again


def goal_landmark(env: MiniWorldVLN) -> Landmark:
    """The landmark whose goal point (`goal_point`, as the episode generator placed it) is the goal."""
    points = [goal_point(env.expert_grid, env.house, lm) for lm in env.house.landmarks]
    return env.house.landmarks[int(np.argmin([np.linalg.norm(p - env.goal) for p in points]))]


class GoalRemoved:
    """Renders the env's current view without the goal object (the entity at `goal_landmark`; the
    entity nearest the goal point can be another one when two objects stand close)."""

    def __init__(self, env: MiniWorldVLN):
        self.env, self._episode, self._landmark = env, (None, None), None

    def landmark(self) -> Landmark:
        """`goal_landmark`, computed once per episode (house and goal point)."""
        house, goal = self._episode
        if house is not self.env.house or not np.array_equal(goal, self.env.goal):
            self._episode, self._landmark = (self.env.house, np.array(self.env.goal)), goal_landmark(self.env)
        return self._landmark

    def __call__(self) -> np.ndarray:
        world, lm = self.env.world, self.landmark()
        ents = [e for e in world.entities if e is not world.agent and hasattr(e, "radius") and e.radius > 0]
        target = min(ents, key=lambda e: float(np.hypot(e.pos[0] - lm.x, e.pos[2] - lm.z)))
        index = world.entities.index(target)
        del world.entities[index]
        try:
            return world.render_obs()
        finally:
            world.entities.insert(index, target)  # where it was: the scene is as before

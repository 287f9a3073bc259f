"""Is the zoo agent a benchmark that can rank pruners? SR on held-out episodes when the agent sees
everything, nothing (black frames), a random 10 % of the tokens, or an oracle's 10 % (the patches that
change most when the goal object is removed from the scene, rendered both ways, then, where the goal
covers fewer patches than the budget, the random pruner's own choice: random plus the goal).

The command line is `tools/zoo_sanity.py`.

The oracle must beat random by >= 10 SR points before the agent is used to compare pruners.
"""

from __future__ import annotations

import numpy as np
import torch
from omegaconf import OmegaConf

from eval.distributed import spawn_pool
from eval.envs.miniworld import MiniWorldVLN, load_miniworld
from eval.loop import run_episode
from eval.metrics import aggregate, standard_errors
from eval.paths import ROOT
from models.streamvln import StreamVLN
from pruners import build_pruner

from .oracle import GoalRemoved, OraclePruner, frame_indices, patch_change
from .teacher import Teacher


class Observed:
    """Env wrapper for one mode: blanks frames (`blind`) or records each frame's oracle patch changes;
    with `steps` (a list) it also appends, per executed step, (patches the goal covers in the frame
    of that step, the search teacher's action there, the agent's action; the agent may have decoded
    the action with its chunk at an earlier frame). The teacher is training's, with
    `conf/train_zoo.yaml`'s `teacher_stop` and `teacher_approach`."""

    def __init__(self, env: MiniWorldVLN, mode: str, changes: list, grid: int, steps: list | None = None):
        self.env, self.mode, self.changes, self.grid, self.steps = env, mode, changes, grid, steps
        self.without, self.teacher, self.goal = GoalRemoved(env), None, 0
        if steps is not None:
            conf = OmegaConf.load(ROOT / "conf" / "train_zoo.yaml")
            stop, approach = float(conf.teacher_stop), str(conf.teacher_approach)
            self._teacher = lambda: Teacher(env, search=True, stop=stop, approach=approach)

    def _see(self, obs: np.ndarray) -> np.ndarray:
        if self.mode == "oracle" or self.steps is not None:
            change = patch_change(obs, self.without(), self.grid)
            self.goal = int((change > 0).sum())
            if self.mode == "oracle":
                self.changes.append(change)
        return np.zeros_like(obs) if self.mode == "blind" else obs

    def reset(self, episode):
        self.changes.clear()
        obs = self._see(self.env.reset(episode))
        if self.steps is not None:
            self.teacher = self._teacher()
        return obs

    def step(self, action, deferred: bool = False):
        """`VLNEnv.step`; the frame is rendered now, deferred or not (this wrapper looks at every frame)."""
        if self.steps is not None:
            self.teacher.observe()
            self.steps.append((self.goal, self.teacher.action(), int(action)))
        return self._see(self.env.step(action))

    def __getattr__(self, name):
        return getattr(self.env, name)


BUCKETS = {"0": (0, 0), "1-2": (1, 2), "3-5": (3, 5), "6+": (6, None)}  # patches the goal covers


def action_table(steps: list[tuple[int, int, int]]) -> dict[str, dict]:
    """Per bucket of `BUCKETS` (patches the goal covers in the current frame): `steps`, `agreement`
    (share of steps where the agent did the teacher's action; nan without steps) and `confusion`,
    4 x 4 counts, teacher's action (row) x agent's (column), 0 STOP, 1 FORWARD, 2 LEFT, 3 RIGHT."""
    out = {}
    for name, (lo, hi) in BUCKETS.items():
        conf = np.zeros((4, 4), dtype=np.int64)
        for goal, want, got in steps:
            if goal >= lo and (hi is None or goal <= hi):
                conf[want, got] += 1
        total = int(conf.sum())
        agree = float(np.trace(conf) / total) if total else float("nan")
        out[name] = {"steps": total, "agreement": agree, "confusion": conf.tolist()}
    return out


MODES = ("full", "blind", "random", "oracle")


def _records(
    checkpoint: str,
    style: str,
    episodes: int,
    ratio: float,
    success_distance: float,
    max_steps: int,
    seed: int,
    modes: tuple[str, ...],
    actions: bool = False,
    camera: dict | None = None,
    part: slice = slice(None),
) -> tuple[dict[str, list[dict]], dict[str, list[tuple[int, int, int]]]]:
    """Per-mode episode records of the held-out episodes `[part]` and, with `actions`, per-mode step
    logs (`Observed.steps`; else empty). `camera`: `MiniWorldVLN`'s camera_height / hfov."""
    model = StreamVLN.from_pretrained(checkpoint, dtype="float32")
    size = model.vision.config.image_size
    env = MiniWorldVLN(image_size=size, success_distance=success_distance, max_steps=max_steps, **(camera or {}))
    eps = load_miniworld("val_unseen", episodes, style)[part]
    changes: list[np.ndarray] = []
    oracle = OraclePruner(changes, ratio=ratio, seed=seed)
    pruners = {
        "full": build_pruner("none"),
        "blind": build_pruner("none"),
        "random": build_pruner("random", ratio=ratio, seed=seed),
        "oracle": oracle,
    }
    out, steps = {}, {}
    with torch.no_grad(), frame_indices(model, oracle):
        for mode in modes:
            model.set_pruner(pruners[mode])
            log = [] if actions else None
            wrapped = Observed(env, mode, changes, model.grid, log)
            out[mode] = [run_episode(model, wrapped, e) for e in eps]
            if actions:
                steps[mode] = log
    return out, steps


def _shard(args: tuple) -> tuple[dict, dict]:
    torch.set_num_threads(1)
    return _records(*args)


def sanity(
    checkpoint: str,
    style: str,
    episodes: int,
    ratio: float,
    success_distance: float,
    max_steps: int = 200,
    seed: int = 0,
    modes: tuple[str, ...] = MODES,
    workers: int = 1,
    actions: bool = False,
    camera: dict | None = None,
) -> dict[str, dict]:
    """Means (rates x100) per mode over the first `episodes` held-out episodes, each with `stderr`
    (`standard_errors`); with both `oracle` and `random`, the oracle's entry also has `gap_vs_random`
    (SR points) and `gap_stderr` (over the paired per-episode differences, ddof 1). With `workers` > 1
    the episodes are split over that many spawned processes (one torch thread each; same results).
    With `actions`, every mode's entry also has `actions`: `action_table` of its steps (an extra
    render per step, to count the goal's patches). `camera`: the env's camera_height / hfov (None: its
    defaults; give the agent's training camera)."""
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise ValueError(f"modes must be a non-empty subset of {', '.join(MODES)}, got {list(modes)}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    args = (checkpoint, style, episodes, ratio, success_distance, max_steps, seed, tuple(modes), actions, camera)
    n = min(workers, episodes)
    if n == 1:
        parts = [_records(*args)]
    else:
        with spawn_pool(n) as pool:
            bounds = [episodes * i // n for i in range(n + 1)]  # contiguous shards, in episode order
            parts = pool.map(_shard, [(*args, slice(a, b)) for a, b in zip(bounds, bounds[1:])])
    records = {m: [r for p, _ in parts for r in p[m]] for m in modes}
    out = {m: {**aggregate(rs), "stderr": standard_errors(rs)} for m, rs in records.items()}
    if actions:
        for m in modes:
            out[m]["actions"] = action_table([s for _, steps in parts for s in steps[m]])
    if {"oracle", "random"} <= set(modes):
        gap, gap_se = paired_gap(records["oracle"], records["random"])
        out["oracle"].update(gap_vs_random=gap, gap_stderr=gap_se)
    return out


def paired_gap(a: list[dict], b: list[dict], key: str = "success") -> tuple[float, float]:
    """Mean of `a - b` over the same episodes and its standard error (`aggregate`, `standard_errors`:
    rates x100, ddof 1; nan for one episode): the paired difference, tighter than two independent
    errors when modes agree."""
    if len(a) != len(b) or not a:
        raise ValueError(f"paired records must be equally many and not empty, got {len(a)} and {len(b)}")
    diff = [{key: float(x[key]) - float(y[key])} for x, y in zip(a, b)]
    return aggregate(diff)[key], standard_errors(diff).get(key, float("nan"))

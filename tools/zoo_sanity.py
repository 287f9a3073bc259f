"""Is the zoo agent a benchmark that can rank pruners? SR on held-out episodes when the agent sees
everything, nothing (black frames), a random 10 % of the tokens, or an oracle's 10 % (the patches that
change most when the goal object is removed from the scene, rendered both ways, then, where the goal
covers fewer patches than the budget, the random pruner's own choice: random plus the goal).

    python tools/zoo_sanity.py zoo/streamvln_zoo_miniworld --style goal --episodes 100
    python tools/zoo_sanity.py zoo/streamvln_zoo_miniworld --modes full,oracle --episodes 30 --actions

The oracle must beat random by >= 10 SR points before the agent is used to compare pruners.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.distributed import spawn_pool  # noqa: E402
from eval.envs.miniworld import Landmark, MiniWorldVLN, _goal_point, load_miniworld  # noqa: E402
from eval.metrics import aggregate, standard_errors  # noqa: E402
from eval.run import run_episode  # noqa: E402
from models.streamvln import StreamVLN  # noqa: E402
from pruners import Pruner, Selection, TokenBatch, build_pruner  # noqa: E402
from pruners.random import random_scores  # noqa: E402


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
    """The landmark whose goal point (`_goal_point`, as the episode generator placed it) is the goal."""
    points = [_goal_point(env.expert_grid, env.house, lm) for lm in env.house.landmarks]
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
            from omegaconf import OmegaConf

            from tools.train_zoo import ROOT, Teacher  # train_zoo imports this module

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

    def step(self, action):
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--style", default="goal", choices=["goal", "r2r", "rxr"])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--ratio", type=float, default=0.9)
    ap.add_argument("--success-distance", type=float, default=1.0)
    ap.add_argument("--max-steps", type=int, default=200, help="per episode (an agent that never stops costs 500)")
    ap.add_argument("--modes", default=",".join(MODES), help="comma-separated subset of " + ", ".join(MODES))
    ap.add_argument("--workers", type=int, default=1, help="processes (one torch thread each)")
    ap.add_argument("--actions", action="store_true", help="also tabulate agent vs teacher actions per step")
    ap.add_argument("--camera-height", type=float, default=None, help="m (default: the env's)")
    ap.add_argument("--hfov", type=float, default=None, help="degrees (default: the env's)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    modes = tuple(m for m in args.modes.split(",") if m)
    res = sanity(
        args.checkpoint,
        args.style,
        args.episodes,
        args.ratio,
        args.success_distance,
        args.max_steps,
        modes=modes,
        workers=args.workers,
        actions=args.actions,
        camera={k: v for k, v in (("camera_height", args.camera_height), ("hfov", args.hfov)) if v is not None},
    )
    print(
        f"{args.episodes} val_unseen {args.style} episodes, greedy decoding, success within {args.success_distance:g} m"
    )
    print("| mode | SR (± s.e.) | SPL | OS | NE (m) | nDTW | steps |\n|---|---|---|---|---|---|---|")
    for mode, m in res.items():
        se = m["stderr"].get("success", float("nan"))
        print(
            f"| {mode} | {m['success']:.1f} ± {se:.1f} | {m['spl']:.1f} | {m['oracle_success']:.1f} | "
            f"{m['navigation_error']:.2f} | {m['ndtw']:.1f} | {m['steps_taken']:.1f} |"
        )
    if "gap_vs_random" in res.get("oracle", {}):
        gap, se = res["oracle"]["gap_vs_random"], res["oracle"]["gap_stderr"]
        verdict = "passes" if gap >= 10 else "fails"
        print(f"oracle - random: {gap:+.1f} ± {se:.1f} SR points (paired s.e.; {verdict} the >= 10 check)")
    if args.actions:
        print(
            "agent vs teacher per step, by patches the goal covers; rows teacher, columns agent (stop fwd left right)"
        )
        for mode, m in res.items():
            for bucket, t in m["actions"].items():
                print(f"  {mode} goal {bucket}: {t['steps']} steps, agree {t['agreement']:.2f}, {t['confusion']}")
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()

"""How many of the goal object's patches each pruner keeps in the current frame, on held-out MiniWorld goal
episodes: a pruner that selects before the LM can only help the agent find the goal if it keeps them (a merging
one, such as ToMe, VisionZip or ours_merge, is counted by the positions it keeps, not by what its means carry).

The command line is `tools/goal_coverage.py`.

Frames: each episode's start frame and, with `--paths` (a run folder of `eval/run.py`), every `--every`-th
frame along that run's own paths (its recorded actions replayed). The goal's patches are those that change
when the frame is rendered without the goal object (`tools/zoo_sanity.py`'s oracle); frames without any are
left out, and so are pruners that select inside the LM. Pruners have their `conf/pruner` settings, as in
`eval/run.py`. Per pruner and ratio: the mean share of the goal's patches kept (%), the share of frames with
at least one kept (%), and the frames counted. Prints a markdown table; `--out` also writes it to a file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from eval.analysis.markdown import markdown_table
from eval.envs.miniworld import MiniWorldVLN
from eval.records import read_jsonl
from models.streamvln import StreamVLN
from pruners import LLMPruner, Pruner
from zoo.oracle import GoalRemoved, patch_change

KINDS = ("start", "path")
PRUNERS = ("ours", "ours_diversity_only", "divprune", "vispruner", "visionzip", "random", "ours_semantics_only")


def goal_frames(
    env: MiniWorldVLN, episodes: list, grid: int, actions: dict[str, list[int]] | None = None, every: int = 3
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """`(kind, frame (H, W, 3), goal patch indices)` of every frame that shows the goal: `start` frames of
    `episodes` and, for those in `actions` (episode id -> recorded actions), `path` frames after every
    `every`-th executed step before the first STOP (0)."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    without, out = GoalRemoved(env), []

    def add(kind: str, obs: np.ndarray) -> None:
        goal = np.flatnonzero(patch_change(obs, without(), grid) > 0)
        if goal.size:
            out.append((kind, obs, goal))

    for episode in episodes:
        add("start", env.reset(episode))
        for t, action in enumerate((actions or {}).get(episode.episode_id, [])):
            if action == 0:
                break
            obs = env.step(action)
            if t % every == every - 1:
                add("path", obs)
    return out


def kept_current(model: StreamVLN, frame: np.ndarray) -> np.ndarray:
    """Indices of the current-frame tokens that `model`'s pruner keeps when `frame` is a call's only frame."""
    model.reset("")
    model.frames.add(frame)
    _, _, info = model.visual_tokens(0, [])
    return np.asarray(info.get("kept_current", range(model.grid * model.grid)))  # unpruned: every token


def share_kept(kept: np.ndarray, goal: np.ndarray) -> float:
    """Share of the `goal` patch indices that are in `kept`, in [0, 1]."""
    if goal.size == 0:
        raise ValueError("goal must hold at least one patch index")
    return float(np.isin(goal, kept).mean())


def coverage(model: StreamVLN, pruner: Pruner, frames: list[tuple[str, np.ndarray, np.ndarray]]) -> dict:
    """Per frame kind: `share` (mean % of the goal's patches kept), `any` (% of frames keeping at least one),
    `frames` (count) and `goal_patches` (mean goal patches a frame)."""
    if isinstance(pruner, LLMPruner):
        raise ValueError(f"pruner {pruner.name!r} selects inside the LM, after every frame token entered it")
    model.set_pruner(pruner)
    shares: dict[str, list[tuple[float, int]]] = {}
    with torch.no_grad():
        for kind, frame, goal in frames:
            shares.setdefault(kind, []).append((share_kept(kept_current(model, frame), goal), goal.size))
    return {
        kind: {
            "share": 100 * float(np.mean([s for s, _ in rows])),
            "any": 100 * float(np.mean([s > 0 for s, _ in rows])),
            "frames": len(rows),
            "goal_patches": float(np.mean([g for _, g in rows])),
        }
        for kind, rows in sorted(shares.items(), key=lambda item: KINDS.index(item[0]))
    }


def table(results: dict[tuple[str, float], dict]) -> str:
    """A markdown table: one row per pruner, ratio and frame kind (`coverage`'s entries)."""
    head = [
        "pruner",
        "ratio",
        "frames",
        "goal patches kept (%)",
        "frames keeping any (%)",
        "count",
        "goal patches a frame",
    ]
    rows = [
        [name, f"{ratio:g}", kind, f"{m['share']:.1f}", f"{m['any']:.1f}", m["frames"], f"{m['goal_patches']:.1f}"]
        for (name, ratio), kinds in results.items()
        for kind, m in kinds.items()
    ]
    return "\n".join(markdown_table(head, rows))


def recorded_actions(run: Path) -> dict[str, list[int]]:
    """Episode id -> actions of a run folder's `episodes.jsonl`."""
    path = run / "episodes.jsonl"
    if not path.exists():
        raise FileNotFoundError(
            f"{path} not found: --paths takes a run folder of eval/run.py (e.g. outputs/.../none_r0)"
        )
    records, _ = read_jsonl(path)  # read-only: a truncated last line (an interrupted write) is left out
    return {r["episode_id"]: r["actions"] for r in records}

"""How many of the goal object's patches each pruner keeps in the current frame, on held-out MiniWorld goal
episodes: a pruner that selects before the LM can only help the agent find the goal if it keeps them (a merging
one, such as ToMe, VisionZip or ours_merge, is counted by the positions it keeps, not by what its means carry).

    python tools/goal_coverage.py zoo/streamvln_zoo_miniworld --episodes 300 --ratios 0.7 0.9
    python tools/goal_coverage.py zoo/streamvln_zoo_miniworld --paths outputs/embedded/none_r0 --path-episodes 100

The library behind it (what it computes, reads and writes): `eval.analysis.coverage`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from eval.analysis.coverage import PRUNERS, coverage, goal_frames, recorded_actions, table
from eval.analysis.tokens import make_pruner
from eval.envs.miniworld import MiniWorldVLN, load_miniworld
from models.streamvln import StreamVLN
from pruners import LLMPruner, build_pruner


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--episodes", type=int, default=300, help="held-out goal episodes (start frames)")
    ap.add_argument("--paths", type=Path, default=None, help="a run folder whose paths to follow")
    ap.add_argument("--path-episodes", type=int, default=100, help="of the episodes, how many paths to follow")
    ap.add_argument("--every", type=int, default=3, help="path frames: after every n-th step")
    ap.add_argument("--pruners", nargs="+", default=list(PRUNERS), help="registry names (conf/pruner)")
    ap.add_argument("--ratios", nargs="+", type=float, default=[0.7, 0.9], help="pruning ratios in [0, 1)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.path_episodes < 0:
        ap.error(f"--episodes must be >= 1 and --path-episodes >= 0, got {args.episodes}, {args.path_episodes}")
    episodes = load_miniworld("val_unseen", args.episodes, "goal")
    actions = None
    if args.paths is not None:
        followed = {e.episode_id for e in episodes[: args.path_episodes]}
        actions = {k: v for k, v in recorded_actions(args.paths).items() if k in followed}
    torch.set_num_threads(args.threads)
    model = StreamVLN.from_pretrained(args.checkpoint, dtype="float32")
    env = MiniWorldVLN(image_size=model.vision.config.image_size, success_distance=1.0, max_steps=120)
    frames = goal_frames(env, episodes, model.grid, actions, args.every)
    inside = [n for n in args.pruners if isinstance(build_pruner(n), LLMPruner)]
    if inside:
        print(f"left out (they select inside the LM): {', '.join(inside)}", file=sys.stderr)
    pruners = {(n, r): make_pruner(n, r) for n in args.pruners if n not in inside for r in args.ratios}
    results = {key: coverage(model, p, frames) for key, p in pruners.items()}
    text = table(results)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()

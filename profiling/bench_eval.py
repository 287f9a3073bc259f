"""Throughput of the embedded benchmark: episodes/s and env steps/s with a backend preset, per pruner,
and where the time goes (render, vision tower, pruner, LLM, the rest of the agent's step).

    python profiling/bench_eval.py --pruners none ours --ratio 0.9 --episodes 6

Building a house's world (once per scene) is not timed. The expert drives
every episode (its actions are executed, the agent's are computed and discarded), so each method
runs the same number of steps on the same frames; methods alternate episode by episode in one
process on one model (`set_pruner`).
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

from eval.analysis.markdown import markdown_table
from eval.envs.miniworld import MiniWorldVLN, load_miniworld
from models import backend_class, list_backends
from pruners import build_pruner

PARTS = ("render", "vision", "pruner", "llm", "other")


class Clock:
    """Seconds per (method, part); `wrap` times a callable into the part of the current method."""

    def __init__(self, methods: list[str]):
        self.stats = {m: defaultdict(float) for m in methods}
        self.method = methods[0]

    def wrap(self, fn, part: str):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.stats[self.method][part] += time.perf_counter() - start

        return timed


def run(
    model_name: str,
    preset: str,
    pruners: list[str],
    ratio: float,
    episodes: int,
    style: str = "r2r",
    size: int = 224,
    max_steps: int = 500,
) -> dict:
    """Per method: seconds in each part (and the whole `act`), steps and episodes."""
    env = MiniWorldVLN(image_size=size, max_steps=max_steps)
    eps = load_miniworld("val_unseen", episodes, style)
    built = {p: build_pruner(p, ratio=ratio) for p in pruners}
    model = backend_class(model_name).from_preset(preset, pruner=built[pruners[0]])
    clock = Clock(pruners)
    model.frames.encode = clock.wrap(model.frames.encode, "vision")
    model.generate = clock.wrap(model.generate, "llm")
    for pruner in built.values():
        pruner.select = clock.wrap(pruner.select, "pruner")
    act, step = clock.wrap(model.act, "act"), clock.wrap(env.step, "render")
    for episode in eps:
        env.reset(episode)  # builds the house (once per scene, untimed)
        for name in pruners:
            clock.method = name
            model.set_pruner(built[name])
            obs = clock.wrap(env.reset, "render")(episode)
            model.reset(episode.instruction)
            while not env.done:
                action = env.expert_action()
                act(obs)
                obs = step(action)
                clock.stats[name]["steps"] += 1
            clock.stats[name]["episodes"] += 1
    return clock.stats


def table(stats: dict) -> str:
    """Markdown: throughput and each part's share of the total (render + act) time."""
    rows = []
    for name, t in stats.items():
        total = t["act"] + t["render"]
        t["other"] = t["act"] - t["vision"] - t["pruner"] - t["llm"]
        shares = [f"{100 * t[k] / total:.0f} %" for k in PARTS]
        rows.append(
            [
                name,
                f"{t['episodes'] / total:.2f}",
                f"{t['steps'] / total:.1f}",
                f"{1e3 * total / t['steps']:.1f}",
                *shares,
            ]
        )
    head = ["pruner", "episodes/s", "steps/s", "ms/step", "render", "vision", "pruner", "LLM", "other"]
    return "\n".join(markdown_table(head, rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="streamvln", choices=list_backends())
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--pruners", nargs="+", default=["none", "ours"])
    ap.add_argument("--ratio", type=float, default=0.9)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--style", default="r2r", choices=["r2r", "rxr"])
    ap.add_argument("--image-size", type=int, default=224)
    args = ap.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    stats = run(args.model, args.preset, args.pruners, args.ratio, args.episodes, args.style, args.image_size)
    print(table(stats))


if __name__ == "__main__":
    main()

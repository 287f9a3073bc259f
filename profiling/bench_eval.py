"""Throughput of the embedded benchmark: episodes/s and env steps/s with a backend preset or checkpoint, per
pruner and frame mode, and where the time goes (render, vision tower, pruner, LLM, the rest of the agent's step).

    python profiling/bench_eval.py --pruners none ours --ratio 0.9 --episodes 6
    python profiling/bench_eval.py --checkpoint zoo/streamvln_zoo_miniworld --style goal --image-size 168 \
        --max-steps 120 --pruners ours --frames eager deferred --episodes 12      # the main job's step

Building a house's world (once per scene) is not timed. The expert drives every episode (its actions are
executed, the agent's are computed and discarded), so each method runs the same number of steps on the same
frames; methods and frame modes alternate episode by episode in one process on one model (`set_pruner`).
Frame modes: `eager` renders every step's frame; `deferred` (what `eval.loop` does) renders only the frames the
agent reads, inside its step (counted as render, not as the agent's other work).
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

from eval.analysis.markdown import markdown_table
from eval.distributed import set_threads
from eval.envs.miniworld import MiniWorldVLN, load_miniworld
from eval.paths import project_path
from models import backend_class, list_backends
from pruners import build_pruner

PARTS = ("render", "vision", "pruner", "llm", "other")
FRAMES = ("eager", "deferred")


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
    checkpoint: str | None = None,
    frames: tuple[str, ...] = ("deferred",),
) -> dict:
    """Per variant (pruner, or `pruner, <mode> frames` with several frame modes): seconds in each part (and in
    the whole `act`, and `render_in_act` of deferred frames), steps, frames rendered and episodes."""
    bad = [f for f in frames if f not in FRAMES]
    if bad:
        raise ValueError(f"frames must be among {FRAMES}, got {bad}")
    env = MiniWorldVLN(image_size=size, max_steps=max_steps)
    eps = load_miniworld("val_unseen", episodes, style)
    built = {p: build_pruner(p, ratio=ratio) for p in pruners}
    cls = backend_class(model_name)
    if checkpoint:
        model = cls.from_pretrained(str(project_path(checkpoint)), pruner=built[pruners[0]], dtype="float32")
    else:
        model = cls.from_preset(preset, pruner=built[pruners[0]])
    variants = {(p if len(frames) == 1 else f"{p}, {f} frames"): (p, f) for p in pruners for f in frames}
    clock = Clock(list(variants))
    model.frames.encode = clock.wrap(model.frames.encode, "vision")
    model.generate = clock.wrap(model.generate, "llm")
    for pruner in built.values():
        pruner.select = clock.wrap(pruner.select, "pruner")
    act, reset, step = clock.wrap(model.act, "act"), clock.wrap(env.reset, "render"), clock.wrap(env.step, "render")

    def counted(view):
        def render():
            clock.stats[clock.method]["rendered"] += 1
            return view()

        return clock.wrap(render, "render_in_act")

    for episode in eps:
        env.reset(episode)  # builds the house (once per scene, untimed)
        for name, (pruner, mode) in variants.items():
            clock.method = name
            model.set_pruner(built[pruner])
            obs = reset(episode)
            clock.stats[name]["rendered"] += 1
            model.reset(episode.instruction)
            while not env.done:
                action = env.expert_action()
                act(obs)
                if mode == "deferred":
                    obs = counted(step(action, deferred=True))
                else:
                    obs = step(action)
                    clock.stats[name]["rendered"] += 1
                clock.stats[name]["steps"] += 1
            clock.stats[name]["episodes"] += 1
    return clock.stats


def table(stats: dict) -> str:
    """Markdown: throughput, frames rendered per step, and each part's time per step (ms) and share of the
    total (render + act) time."""
    rows = []
    for name, t in stats.items():
        total = t["act"] + t["render"]
        inside = t.get("render_in_act", 0.0)
        parts = {k: t.get(k, 0.0) for k in ("vision", "pruner", "llm")}
        parts.update(render=t["render"] + inside, other=t["act"] - inside - sum(parts.values()))
        cells = [f"{1e3 * parts[k] / t['steps']:.2f} ({100 * parts[k] / total:.0f} %)" for k in PARTS]
        rendered = t.get("rendered", t["steps"] + t["episodes"]) / t["steps"]
        rows.append(
            [name, f"{t['episodes'] / total:.2f}", f"{t['steps'] / total:.1f}", f"{1e3 * total / t['steps']:.2f}",
             f"{rendered:.2f}", *cells]
        )  # fmt: skip
    head = ["variant", "episodes/s", "steps/s", "ms/step", "frames rendered / step"]
    head += [f"{p} ms (share)" for p in ("render", "vision", "pruner", "LLM", "other")]
    return "\n".join(markdown_table(head, rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="streamvln", choices=list_backends())
    ap.add_argument("--preset", default="tiny")
    ap.add_argument(
        "--checkpoint", help="a checkpoint folder (instead of the preset; float32), e.g. zoo/streamvln_zoo_miniworld"
    )
    ap.add_argument("--frames", nargs="+", default=["deferred"], choices=FRAMES, help="frame modes, alternated")
    ap.add_argument("--max-steps", type=int, default=500, help="env step limit")
    ap.add_argument("--threads", type=int, default=1, help="torch and renderer threads (as each eval worker)")
    ap.add_argument("--pruners", nargs="+", default=["none", "ours"])
    ap.add_argument("--ratio", type=float, default=0.9)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--style", default="r2r", choices=["r2r", "rxr", "goal"])
    ap.add_argument("--image-size", type=int, default=224)
    args = ap.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    set_threads(args.threads)
    stats = run(args.model, args.preset, args.pruners, args.ratio, args.episodes, args.style, args.image_size,
                args.max_steps, args.checkpoint, tuple(args.frames))  # fmt: skip
    print(table(stats))


if __name__ == "__main__":
    main()

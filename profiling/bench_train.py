"""Seconds per training update of the zoo trainer (`tools/train_zoo.fit`'s loss, backward, AdamW step)
with the LM in passes of similar lengths (`split` 2: `lm_split=2`, the trainer's default) against one padded
pass (`inf`), and with the LM's last layer at the target positions only (`lm_last_layer=targets`), side by
side on the same batches of expert goal rollouts, with `conf/train_zoo.yaml`'s model.

    python profiling/bench_train.py --episodes 8 --updates 10

The settings alternate update by update on copies of one model (same weights, same batches, same
pruned views), so they see the same data; the loss column checks that they compute the same loss.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.envs.miniworld import MiniWorldVLN, load_miniworld  # noqa: E402
from tools.train_zoo import batch_loss, optimiser, pruned_view, recipe_model, rollout  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ONE_PASS = "one pass (split inf)"
SETTINGS = {  # name: (lm_split, lm_last_layer)
    "grouped (split 2)": (2.0, "all"),
    ONE_PASS: (float("inf"), "all"),
    "grouped, last layer at targets": (2.0, "targets"),
}


def run(episodes: int, updates: int, seed: int = 0, image_size: int | None = None) -> dict:
    """Per setting: mean seconds per update and mean loss over `updates` batches (after one warm-up);
    `image_size` over the recipe's (tests)."""
    cfg = OmegaConf.load(ROOT / "conf" / "train_zoo.yaml")
    model = recipe_model(cfg, seed, None if image_size is None else {"image_size": image_size})
    env = MiniWorldVLN(image_size=model.vision.config.image_size, success_distance=1.0, max_steps=int(cfg.max_steps))
    data = [
        rollout(env, e, None, 1.0, np.random.default_rng(i), cfg, True, model.grid)
        for i, e in enumerate(load_miniworld("train", episodes, "goal"))
    ]
    items = [(ro, t, chunk) for ro in data for t, chunk in ro.calls]
    models = {name: copy.deepcopy(model).train() for name in SETTINGS}
    optims = {name: optimiser(m, cfg, updates + 1) for name, m in models.items()}
    stats = {name: {"seconds": 0.0, "loss": 0.0} for name in SETTINGS}
    rng = np.random.default_rng(seed)
    for step in range(updates + 1):
        batch = [items[i] for i in rng.permutation(len(items))[: int(cfg.batch_size)]]
        views = [
            pruned_view(ro, t, model.window_size, model.grid**2, model.num_history, cfg, rng) for ro, t, _ in batch
        ]
        for name, (split, last_layer) in SETTINGS.items():
            m, (opt, sched) = models[name], optims[name]
            start = time.perf_counter()
            loss = batch_loss(m, batch, views, split=split, last_layer=last_layer)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if step:  # the first update warms up
                stats[name]["seconds"] += (time.perf_counter() - start) / updates
                stats[name]["loss"] += loss.item() / updates
    return stats


def table(stats: dict) -> str:
    """A markdown table: per setting, seconds per update, its ratio to one pass and the mean loss."""
    base = stats[ONE_PASS]["seconds"]
    rows = [f"| {n} | {s['seconds']:.3f} | {s['seconds'] / base:.2f}x | {s['loss']:.4f} |" for n, s in stats.items()]
    return "\n".join(["| LM | s / update | vs one pass | mean loss |", "|---|---|---|---|", *rows])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=8, help="expert goal rollouts to draw batches from")
    parser.add_argument("--updates", type=int, default=10, help="timed updates per setting")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(table(run(args.episodes, args.updates)))


if __name__ == "__main__":
    main()

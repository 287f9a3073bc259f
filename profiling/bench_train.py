"""Seconds per training update of the zoo trainer (`tools/train_zoo.fit`'s loss, backward, AdamW step)
with the LM in passes of similar lengths (`split` 2: `lm_split=2`, the trainer's default) against one padded
pass (`inf`), with the LM's last layer at the target positions only (`lm_last_layer=targets`), and with that
batch shared out to two processes of one thread each (`update_procs=2`), then without gradients through
the memory frames' tower features (`memory_grad=false`), all with two memory frames a call, and with one
(`model.num_history=1`, the trainer's default), side by side on the same batches of expert goal rollouts,
with `conf/train_zoo.yaml`'s model and batch size.

    python profiling/bench_train.py --episodes 8 --updates 10

The settings alternate update by update on copies of one model (same weights, same batches, same
pruned views), so they see the same data; the loss column checks that the exact settings compute the
same loss (the last two compute another gradient or see fewer frames, so their losses differ).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import time

import numpy as np
import torch
from omegaconf import OmegaConf

from eval.analysis.markdown import markdown_table
from eval.distributed import spawn_pool
from eval.envs.miniworld import MiniWorldVLN, load_miniworld
from eval.paths import ROOT
from zoo.trainer import backward_batch, helper_start, optimiser, pruned_view, recipe_model, rollout

ONE_PASS = "one pass (split inf)"
SETTINGS = {  # name: (lm_split, lm_last_layer, update_procs, memory_grad, memory frames a call)
    "grouped (split 2)": (2.0, "all", 1, True, 2),
    ONE_PASS: (float("inf"), "all", 1, True, 2),
    "grouped, last layer at targets": (2.0, "targets", 1, True, 2),
    "grouped, targets, 2 processes": (2.0, "targets", 2, True, 2),
    "grouped, targets, 2 processes, no memory-frame gradient": (2.0, "targets", 2, False, 2),
    "grouped, targets, 2 processes, 1 memory frame": (2.0, "targets", 2, True, 1),
}


def run(episodes: int, updates: int, seed: int = 0, image_size: int | None = None, threads: int = 2) -> dict:
    """Per setting: mean seconds per update and mean loss over `updates` batches (after one warm-up);
    `image_size` over the recipe's (tests). One-process settings use `threads` torch threads; with
    `update_procs` processes each has one (the helpers wait in pools, one per memory-frame count, while
    the others run). Each update's views draw the same prune choices for every memory-frame count."""
    cfg = OmegaConf.load(ROOT / "conf" / "train_zoo.yaml")
    model = recipe_model(cfg, seed, None if image_size is None else {"image_size": image_size})
    env = MiniWorldVLN(image_size=model.vision.config.image_size, success_distance=1.0, max_steps=int(cfg.max_steps))
    data = [
        rollout(env, e, None, 1.0, np.random.default_rng(i), cfg, True, model.grid)
        for i, e in enumerate(load_miniworld("train", episodes, "goal"))
    ]
    items = [(ro, t, chunk) for ro in data for t, chunk in ro.calls]
    models = {name: recipe_copy(model, h) for name, (*_, h) in SETTINGS.items()}
    histories = sorted({m.num_history for m in models.values()})
    optims = {name: optimiser(m, cfg, updates + 1) for name, m in models.items()}
    stats = {name: {"seconds": 0.0, "loss": 0.0} for name in SETTINGS}
    rng = np.random.default_rng(seed)
    helpers = max(s[2] for s in SETTINGS.values()) - 1
    with contextlib.ExitStack() as stack:
        pools = {h: stack.enter_context(spawn_pool(helpers, helper_start, (recipe_copy(model, h),))) for h in histories}
        for step in range(updates + 1):
            batch = [items[i] for i in rng.permutation(len(items))[: int(cfg.batch_size)]]
            views = {
                h: [
                    pruned_view(ro, t, model.window_size, model.grid**2, h, cfg, np.random.default_rng([seed, step, j]))
                    for j, (ro, t, _) in enumerate(batch)
                ]
                for h in histories
            }
            for name, (split, last_layer, procs, memory_grad, _) in SETTINGS.items():
                m, (opt, sched) = models[name], optims[name]
                torch.set_num_threads(threads if procs == 1 else 1)
                start = time.perf_counter()
                opt.zero_grad(set_to_none=True)
                pool = pools[m.num_history] if procs > 1 else None
                loss = backward_batch(m, batch, views[m.num_history], 1.0, split, last_layer, procs, pool, memory_grad)
                opt.step()
                sched.step()
                if step:  # the first update warms up
                    stats[name]["seconds"] += (time.perf_counter() - start) / updates
                    stats[name]["loss"] += loss / updates
    torch.set_num_threads(threads)
    return stats


def recipe_copy(model, history: int):
    """A training copy of `model` with `history` memory frames a call (a setting's or an update helper's)."""
    m = copy.deepcopy(model).train()
    m.num_history = history
    return m


def table(stats: dict) -> str:
    """A markdown table: per setting, seconds per update, its ratio to one pass and the mean loss."""
    base = stats[ONE_PASS]["seconds"]
    rows = [[n, f"{s['seconds']:.3f}", f"{s['seconds'] / base:.2f}x", f"{s['loss']:.4f}"] for n, s in stats.items()]
    return "\n".join(markdown_table(["LM", "s / update", "vs one pass", "mean loss"], rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=8, help="expert goal rollouts to draw batches from")
    parser.add_argument("--updates", type=int, default=10, help="timed updates per setting")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    print(table(run(args.episodes, args.updates, threads=args.threads)))


if __name__ == "__main__":
    main()

"""Train the model-zoo agent: the StreamVLN architecture (`model.preset=zoo_miniworld`) on the embedded
MiniWorld benchmark, by behaviour cloning of the shortest-path expert and DAgger rounds.

The command line is `tools/train_zoo.py`.

Every sample is one model call: the instruction, the call's memory frames and current frame, and as
target the expert's next `chunk` actions written as StreamVLN's action symbols followed by
`<|im_end|>`, scored with the next-token loss on those tokens only (the prompt is StreamVLN's, so the
trained agent runs through the same code path, and every pruner, as any backend). Curriculum: the
stages in order (e.g. single-room object goals, then R2R-like episodes); after behaviour cloning on
expert rollouts, each DAgger round rolls the current agent out (the expert's action executed with
probability `beta`), labels the visited call states with the expert's chunk and retrains on the
union; one cosine learning-rate cycle spans a stage's behaviour cloning and DAgger updates.
The teacher (`Teacher`) is the shortest-path expert made imitable: it stops well inside the success
radius and, on object goals, searches by turning left until the goal object has been in view.
Deterministic from `seed` on one machine (another CPU may round differently); writes the checkpoint
(StreamVLN release layout) and `train.json` (config, held-out checks with the updates run before each,
minutes in all and per phase) to `out`, curves to wandb (offline).
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf

from eval.distributed import spawn_pool
from eval.envs.miniworld import MiniWorldVLN, load_miniworld
from eval.loop import run_episode
from eval.metrics import aggregate
from models.llm import hidden_at
from models.streamvln import ACTIONS, PRESETS, StreamVLN, history_indices
from models.vision import to_pixels
from pruners.budget import keep_count

from .oracle import GoalRemoved, OraclePruner, frame_indices, goal_first, patch_change
from .teacher import Teacher

SYMBOLS = {v: k for k, v in ACTIONS.items()}
LAST_LAYER = ("all", "targets")  # `lm_last_layer`: where the LM's last layer runs in training


@dataclass
class Rollout:
    """One episode's frames `(T + 1, S, S, 3)` uint8 (or a step -> frame dict: `_frames_only`), its
    instruction and the labelled call steps."""

    instruction: str
    frames: np.ndarray
    calls: list[tuple[int, list[int]]] = field(default_factory=list)  # (step, expert chunk)
    goal_change: np.ndarray | None = None  # (T + 1, N) per-patch pixel change without the goal object
    view: float | None = None  # the ratio of the views the agent acted on (`rollout_views`); None: whole frames


def rollout(env, episode, model: StreamVLN | None, beta: float, rng, cfg, search: bool, grid: int = 8) -> Rollout:
    """Run one episode, executing the teacher's action with probability `beta` (always without a
    model) and the model's otherwise; label every visited step with the teacher's next `cfg.chunk`
    actions (each a possible call state: the agent calls the model every `window` steps). With
    `cfg.prune_fraction` > 0 each frame's goal patches on the `grid x grid` patches are recorded too.
    With probability `cfg.rollout_views` (with a model) the agent acts on views at a ratio drawn from
    `cfg.prune_ratios` in every call (`OraclePruner`: the goal's patches, then random others), so the
    teacher also labels the states that an agent seeing few tokens gets into. With a model the
    teacher stops within `cfg.dagger_stop` m where that is set (else `cfg.teacher_stop`): a stop
    wider than the expert rollouts' labels STOP in every state of the agent's that is already well
    inside the success radius, instead of a last step towards a goal point it cannot see."""
    obs = env.reset(episode)
    dagger_stop = None if model is None else cfg.dagger_stop  # DAgger: STOP wherever within it
    stop = float(cfg.teacher_stop if dagger_stop is None else dagger_stop)
    teacher = Teacher(env, search, stop, str(cfg.teacher_approach))
    frames, calls = [obs], []
    share = float(cfg.rollout_views)
    view = (
        float(rng.choice(list(cfg.prune_ratios))) if model is not None and share > 0 and rng.random() < share else None
    )
    without = GoalRemoved(env) if float(cfg.prune_fraction) > 0 or view is not None else None
    changes = [patch_change(obs, without(), grid)] if without else None
    oracle = None if view is None else OraclePruner(changes, ratio=view, seed=int(rng.integers(2**31)))
    if model is not None:
        unpruned = model.pruner
        model.set_pruner(oracle or unpruned)
        model.reset(episode.instruction)
    try:
        with frame_indices(model, oracle) if oracle else contextlib.nullcontext():
            for t in range(int(cfg.max_steps)):
                if env.done:
                    break
                teacher.observe()
                calls.append((t, teacher.chunk(int(cfg.chunk))))
                agent_action = model.act(obs) if model is not None else None
                expert = calls[-1][1][0]
                action = expert if agent_action is None or rng.random() < beta else agent_action
                obs = env.step(action)
                frames.append(obs)
                if without:
                    changes.append(patch_change(obs, without(), grid))
    finally:
        if model is not None:
            model.set_pruner(unpruned)
    goal_change = None if changes is None else np.stack(changes)
    return Rollout(episode.instruction, np.stack(frames), calls, goal_change, view)


def memory_frames(t: int, n: int, window: int) -> list[int]:
    """The memory frames of a call at step `t`: the agent's own (`history_indices`) at its call steps
    (multiples of `window`); at the other labelled steps `n` evenly spaced earlier frames, as a call
    there would get them (fewer in the first steps)."""
    if t % window == 0:
        return history_indices(t, n)
    return sorted({int(i) for i in np.linspace(0, t, min(n, t), endpoint=False)})


def target_ids(model: StreamVLN, chunk: list[int]) -> list[int]:
    text = "".join(SYMBOLS[a] for a in chunk) + "<|im_end|>"
    return model.tokenizer(text, add_special_tokens=False).input_ids


def pruned_view(ro: Rollout, t: int, window: int, n: int, history: int, cfg, rng) -> list[np.ndarray] | None:
    """With probability `cfg.prune_fraction` (rollouts with `goal_change` only), the kept patches of
    each frame of the call at step `t` (memory frames, then the current one) at a ratio drawn from
    `cfg.prune_ratios`: the goal object's patches, then others at random (`goal_first`); else None."""
    if ro.goal_change is None or rng.random() >= float(cfg.prune_fraction):
        return None
    k = keep_count(n, float(rng.choice(list(cfg.prune_ratios))))
    frames = [*memory_frames(t, history, window), t]
    return [goal_first(ro.goal_change[i], k, rng.random(n)) for i in frames]


def target_logits(
    model: StreamVLN,
    items: list[tuple[Rollout, int, list[int]]],
    views=None,
    split: float = math.inf,
    last_layer: str = "all",
    memory_grad: bool = True,
):
    """Teacher-forced logits `(T, V)` at the target positions of a batch of calls (memory + current
    frame) and the target ids `(T,)`; `views` (one per item, see `pruned_view`) keeps only those
    patches of a call's frames, at their unpruned positions when the model has `keep_positions`
    (as a pruned call at inference). The LM runs in passes of similar lengths (`groups`, `split`),
    its last layer over every position or the targets only (`last_layer`, `_scored_logits`).
    `memory_grad` False: the tower encodes the memory frames without gradient (`_tower`)."""
    if last_layer not in LAST_LAYER:
        raise ValueError(f"last_layer must be one of {LAST_LAYER}, got {last_layer!r}")
    frame_lists = [(memory_frames(t, model.num_history, model.window_size), t) for _, t, _ in items]
    pixels = to_pixels([ro.frames[i] for (ro, _, _), (hist, t) in zip(items, frame_lists) for i in [*hist, t]])
    memory = [m for hist, _ in frame_lists for m in [True] * len(hist) + [False]]
    feats = _tower(model, pixels.to(model.device), None if memory_grad else memory)  # (F, N, Dv)
    tokens = model.mm_projector(feats)  # (F, N, H)
    n = tokens.shape[1]
    emb = model.llm.get_input_embeddings()
    seqs, labels, positions, offset = [], [], [], 0
    for j, ((ro, t, chunk), (hist, _)) in enumerate(zip(items, frame_lists)):
        frames = tokens[offset : offset + len(hist) + 1]  # (f, N, H)
        offset += len(hist) + 1
        keep = None if views is None else views[j]
        kept = None
        if keep is not None:
            frames = [f[torch.as_tensor(i, device=f.device)] for f, i in zip(frames, keep)]
            memory = np.concatenate([i + m * n for m, i in enumerate(keep[:-1])]) if hist else None
            kept = model.kept_layout({"kept_current": keep[-1], "kept_history": memory}, hist)
        mem = torch.cat(list(frames[:-1])) if hist else None
        model.instruction = ro.instruction
        prompt, _, offsets = model.embed_prompt(model.prompt_text(True, bool(hist)), frames[-1], mem, kept)
        target = torch.tensor(target_ids(model, chunk), device=model.device)
        seqs.append(torch.cat([prompt[0], emb(target[:-1])]))
        labels.append(torch.cat([torch.full((prompt.shape[1] - 1,), -100, device=model.device), target]))
        positions.append(torch.cat([offsets, offsets[-1] + torch.arange(1, target.numel(), device=model.device)]))
    passes = groups(seqs, split)
    logits = [
        _scored_logits(model, [seqs[i] for i in g], [labels[i] for i in g], [positions[i] for i in g], last_layer)
        for g in passes
    ]
    order = [i for g in passes for i in g]
    counts = [int((labels[i] != -100).sum()) for i in order]
    parts = dict(zip(order, torch.cat(logits).split(counts)))  # each item's target logits
    by_item = [parts[i] for i in range(len(items))]
    return torch.cat(by_item), torch.cat([lab[lab != -100] for lab in labels])  # (T, V), (T,): item by item


def _tower(model: StreamVLN, pixels: torch.Tensor, memory: list[bool] | None) -> torch.Tensor:
    """The tower's features `(F, N, Dv)` of frames `(F, 3, S, S)`: all in one pass (`memory` None),
    or the current frames with gradient and the memory ones (`memory[f]` True) without, in a second
    pass under `no_grad` (their backward is ~2/3 of the tower's; the LM's gradient still reaches the
    projector through them), put back in frame order."""
    if memory is None or not any(memory):
        return model.vision.encode(pixels)[0]
    mask = torch.tensor(memory, device=pixels.device)
    current = model.vision.encode(pixels[~mask])[0]  # (Fc, N, Dv)
    with torch.no_grad():
        past = model.vision.encode(pixels[mask])[0]  # (Fm, N, Dv)
    order = torch.cat([torch.nonzero(~mask)[:, 0], torch.nonzero(mask)[:, 0]])  # frame of each row
    return torch.cat([current, past])[torch.argsort(order)]


def groups(seqs: list[torch.Tensor], split: float = math.inf) -> list[list[int]]:
    """The batch's items in LM passes of similar lengths: longest first, a new pass whenever an item
    is under 1 / `split` of the pass's longest (pruned calls are a fraction of an unpruned one's
    length; padding them to it costs ~1.35x the update time; inf: one pass). Each pass lists its
    items in batch order (so `inf` computes exactly what one padded batch does)."""
    if not split >= 1:
        raise ValueError(f"split must be >= 1 (inf: one pass), got {split}")
    order = sorted(range(len(seqs)), key=lambda i: -seqs[i].shape[0])
    out: list[list[int]] = []
    for i in order:
        if not out or split * seqs[i].shape[0] < seqs[out[-1][0]].shape[0]:  # out[-1][0]: the pass's longest
            out.append([])
        out[-1].append(i)
    return [sorted(g) for g in out]


def _scored_logits(model: StreamVLN, seqs, labels, positions, last_layer: str = "all") -> torch.Tensor:
    """One LM pass over right-padded sequences: the logits `(T, V)` at their target positions, with
    the last decoder layer over every position (`all`) or at the target positions alone (`targets`,
    `hidden_at`)."""
    length = max(s.shape[0] for s in seqs)
    x = torch.stack([F.pad(s, (0, 0, 0, length - s.shape[0])) for s in seqs])  # (B, L, H), right-padded
    y = torch.stack([F.pad(lab, (0, length - lab.shape[0]), value=-100) for lab in labels])
    pos = torch.stack(
        [torch.cat([p, p[-1] + torch.arange(1, length - p.numel() + 1, device=p.device)]) for p in positions]
    )
    # causal attention never looks right, so right padding needs no mask (and SDPA keeps its fused kernel)
    if last_layer == "all":
        hidden = model.llm.model(inputs_embeds=x, position_ids=pos).last_hidden_state  # (B, L, H)
        return model.llm.lm_head(hidden[y != -100])  # (T, V): the head runs on the target positions only
    target = y != -100  # (B, L)
    counts = target.sum(1)
    rank = torch.arange(int(counts.max()), device=y.device)  # (P,)
    valid = rank[None, :] < counts[:, None]  # (B, P)
    rows = torch.sort(torch.where(target, torch.arange(length, device=y.device), length), dim=1).values
    rows = torch.where(valid, rows[:, : rank.numel()], 0)  # (B, P): each item's target rows, ascending; 0 pads
    return model.llm.lm_head(hidden_at(model.llm, x, pos, rows)[valid])  # (T, V), in `hidden[y != -100]` order


def batch_loss(
    model: StreamVLN,
    items: list[tuple[Rollout, int, list[int]]],
    views=None,
    stop_weight: float = 1.0,
    split: float = math.inf,
    last_layer: str = "all",
    memory_grad: bool = True,
) -> torch.Tensor:
    """Weighted mean next-token loss on the target tokens (`target_logits`): the tokens of chunks that
    end in STOP weigh `stop_weight`, the others 1 (1: the plain mean). STOP is one label in ~27 per
    expert episode and rarer still in DAgger rollouts that wander, so runs can drift to never stopping."""
    if not stop_weight > 0:
        raise ValueError(f"stop_weight must be > 0, got {stop_weight}")
    logits, targets = target_logits(model, items, views, split, last_layer, memory_grad)
    loss = F.cross_entropy(logits.float(), targets, reduction="none")  # (T,)
    if stop_weight == 1.0:
        return loss.mean()
    weights = torch.cat(token_weights(model, items, stop_weight)).to(loss.device)  # (T,): item by item
    return (weights * loss).sum() / weights.sum()


def token_weights(model: StreamVLN, items, stop_weight: float) -> list[torch.Tensor]:
    """Per item, the loss weight of each of its target tokens: `stop_weight` in chunks that end in STOP, else 1."""
    return [torch.full((len(target_ids(model, c)),), stop_weight if 0 in c else 1.0) for _, _, c in items]


def shares(views, frames: list[int], n: int, parts: int) -> list[list[int]]:
    """A batch's item indices in `parts` shares of similar cost: items by kept patches (a view's, else
    `frames[j] * n`), most first (ties: batch order), dealt out in turn; each share in batch order."""
    cost = [f * n if v is None else sum(len(i) for i in v) for v, f in zip(views, frames)]
    order = sorted(range(len(cost)), key=lambda j: -cost[j])
    return [sorted(order[k::parts]) for k in range(parts)]


def _share_grads(model: StreamVLN, task: tuple) -> tuple[float, np.ndarray, list[bool]]:
    """One share of a batch: its part of the batch loss, sum(w * loss) / `total` over its target tokens
    (`total`: the whole batch's weight), that part's gradient as one flat float32 vector (zeros where a
    parameter gets none) and which parameters get one."""
    items, views, weights, total, split, last_layer, memory_grad = task
    logits, targets = target_logits(model, items, views, split, last_layer, memory_grad)
    loss = (weights.to(logits.device) * F.cross_entropy(logits.float(), targets, reduction="none")).sum() / total
    params = list(model.parameters())
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    flat = torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for p, g in zip(params, grads)])
    return loss.item(), flat.detach().cpu().numpy(), [g is not None for g in grads]


_HELPER: dict = {}  # an update helper's model copy (`backward_batch`)


def helper_start(model: StreamVLN) -> None:
    torch.set_num_threads(1)
    _HELPER["model"] = model.train()


def _helper_share(job: tuple) -> tuple[float, np.ndarray, list[bool]]:
    """`_share_grads` in an update helper, at the weights `job[0]` (one flat float32 vector)."""
    weights, task = job
    model = _HELPER["model"]
    with torch.no_grad():
        params = list(model.parameters())
        for p, w in zip(params, torch.from_numpy(weights.copy()).split([p.numel() for p in params])):
            p.copy_(w.view_as(p))
    return _share_grads(model, task)


def _frames_only(model: StreamVLN, items) -> list:
    """`items` with rollouts that hold only the frames their calls read (a step -> frame dict), to send."""
    out = []
    for ro, t, chunk in items:
        steps = [*memory_frames(t, model.num_history, model.window_size), t]
        out.append((Rollout(ro.instruction, {i: ro.frames[i] for i in steps}), t, chunk))
    return out


def backward_batch(
    model: StreamVLN,
    items: list[tuple[Rollout, int, list[int]]],
    views=None,
    stop_weight: float = 1.0,
    split: float = math.inf,
    last_layer: str = "all",
    procs: int = 1,
    pool=None,
    memory_grad: bool = True,
) -> float:
    """The gradient of `batch_loss` into the parameters' `.grad` (which must be cleared); returns the
    loss. `procs` > 1: data parallel, the same loss up to float rounding: the batch in `procs` shares
    of similar cost (`shares`), each share's part of the loss differentiated alone (`_share_grads`), the
    first here and the others by `pool`'s update helpers (`helper_start`, one torch thread each) or,
    without a pool, here in turn; the parts' gradients are summed in share order. `memory_grad`: as in
    `target_logits`."""
    if isinstance(procs, bool) or not isinstance(procs, int) or procs < 1:
        raise ValueError(f"procs must be an int >= 1, got {procs!r}")
    if procs == 1:
        loss = batch_loss(model, items, views, stop_weight, split, last_layer, memory_grad)
        loss.backward()
        return loss.item()
    if not stop_weight > 0:
        raise ValueError(f"stop_weight must be > 0, got {stop_weight}")
    views = [None] * len(items) if views is None else views
    frames = [len(memory_frames(t, model.num_history, model.window_size)) + 1 for _, t, _ in items]
    weights = token_weights(model, items, stop_weight)
    total = float(torch.cat(weights).sum())
    tasks = [
        ([items[j] for j in share], [views[j] for j in share], torch.cat([weights[j] for j in share]), total)
        for share in shares(views, frames, model.grid**2, procs)
        if share  # a batch of fewer items than processes leaves some out
    ]
    params = list(model.parameters())
    passes = (split, last_layer, memory_grad)
    pending = []
    if pool is not None:
        now = torch.cat([p.detach().reshape(-1) for p in params]).cpu().numpy()
        pending = [
            pool.apply_async(_helper_share, ((now, (_frames_only(model, it), v, w, tot, *passes)),))
            for it, v, w, tot in tasks[1:]
        ]
        tasks = tasks[:1]
    results = [_share_grads(model, (*task, *passes)) for task in tasks] + [job.get() for job in pending]
    flat = torch.from_numpy(results[0][1].copy())
    for _, grads, _ in results[1:]:
        flat += torch.from_numpy(grads)
    used = [any(r[2][i] for r in results) for i in range(len(params))]
    for p, g, u in zip(params, flat.split([p.numel() for p in params]), used):
        if u:
            p.grad = g.view_as(p).to(p.device, p.dtype).clone()
    return sum(r[0] for r in results)


def optimiser(model, cfg, steps: int):
    """AdamW with one cosine cycle (5 % warm-up) over `steps` updates."""
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    return opt, torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps, pct_start=0.05)


def fit(model, data: list[Rollout], steps: int, cfg, rng, log, deadline: float, optim=None, ema=None) -> int:
    """`steps` updates on batches of the call samples in `data` (reshuffled passes), with `optim`
    (optimiser and schedule, continued across calls) or a fresh `optimiser(model, cfg, steps)`; an
    `averaged` model `ema` takes in the weights after every update. `cfg.update_procs` > 1: each
    update's batch is shared out to that many processes of one torch thread each (`backward_batch`).
    Returns the updates run (fewer than `steps` when `deadline` passes)."""
    if steps <= 0:
        return 0
    items = [(ro, t, chunk) for ro in data for t, chunk in ro.calls]
    opt, sched = optim or optimiser(model, cfg, steps)
    procs = int(cfg.update_procs)
    model.train()
    order, done = [], 0
    with contextlib.ExitStack() as stack:
        pool = None
        if procs > 1:
            threads = torch.get_num_threads()
            stack.callback(torch.set_num_threads, threads)
            torch.set_num_threads(1)
            helper = copy.deepcopy(model).to("cpu")
            pool = stack.enter_context(spawn_pool(procs - 1, helper_start, (helper,)))
        for step in range(steps):
            if time.time() > deadline:
                break
            if len(order) < cfg.batch_size:
                order += rng.permutation(len(items)).tolist()
            batch = [items[i] for i in order[: cfg.batch_size]]
            del order[: cfg.batch_size]
            grid = (model.grid**2, model.num_history)
            views = [pruned_view(ro, t, model.window_size, *grid, cfg, rng) for ro, t, _ in batch]
            opt.zero_grad(set_to_none=True)
            loss = backward_batch(
                model,
                batch,
                views,
                float(cfg.stop_weight),
                float(cfg.lm_split),
                str(cfg.lm_last_layer),
                procs,
                pool,
                bool(cfg.memory_grad),
            )
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            if ema is not None:
                ema.update_parameters(model)
            done += 1
            log({"loss": loss, "lr": sched.get_last_lr()[0]})
            if step % 50 == 0 or step == steps - 1:
                print(f"  step {step + 1}/{steps} loss {loss:.3f} lr {sched.get_last_lr()[0]:.2e}", flush=True)
    model.eval()
    return done


_WORKER: dict = {}  # a worker's env, model copy and config (`Workers`)


def _start(model: StreamVLN | None, env: MiniWorldVLN | dict, cfg, threads: int) -> None:
    torch.set_num_threads(threads)
    env = env if isinstance(env, MiniWorldVLN) else MiniWorldVLN(**env)
    _WORKER.update(model=model, env=env, cfg=cfg)


def _work(task: tuple) -> Rollout | dict:
    """One task: `("eval", episode)` -> `run_episode`'s record (greedy decoding); `("rollout",
    episode, beta, seed, search, grid)` -> `rollout` with its own generator seeded by `seed`."""
    model, env, cfg = _WORKER["model"], _WORKER["env"], _WORKER["cfg"]
    with torch.no_grad():
        if task[0] == "eval":
            return run_episode(model, env, task[1])
        _, episode, beta, seed, search, grid = task
        return rollout(env, episode, model, beta, np.random.default_rng(seed), cfg, search, grid)


class Workers:
    """Runs rollouts and held-out episodes in `n` spawned processes (one torch thread each, its own
    env and a CPU copy of the current model), or in this process when `n` is 1; results come in task
    order, and each rollout draws from its own seed, so they do not depend on `n`."""

    def __init__(self, n: int, env: MiniWorldVLN, cfg, threads: int):
        if n < 1:
            raise ValueError(f"workers must be >= 1, got {n}")
        self.n, self.env, self.cfg, self.threads = n, env, cfg, threads
        self.spec = dict(
            image_size=env.image_size,
            success_distance=env.success_distance,
            max_steps=env.max_steps,
            camera_height=env.camera_height,
            hfov=env.hfov,
        )

    def map(self, model: StreamVLN | None, tasks: list[tuple]) -> list:
        if self.n == 1 or len(tasks) < 2:
            _start(model, self.env, self.cfg, self.threads)
            return [_work(t) for t in tasks]
        cpu = None if model is None else copy.deepcopy(model).to("cpu")
        with spawn_pool(min(self.n, len(tasks)), _start, (cpu, self.spec, self.cfg, 1)) as pool:
            return pool.map(_work, tasks, chunksize=1)


def rollout_seed(seed: int, *path: int) -> np.random.SeedSequence:
    """The generator seed of one rollout, from the run's seed and its (stage, round, episode) index."""
    return np.random.SeedSequence([int(seed), *map(int, path)])


def evaluate(model: StreamVLN, workers: Workers, episodes) -> dict:
    """Means (rates x100) of the agent's own rollouts (greedy decoding)."""
    return aggregate(workers.map(model, [("eval", e) for e in episodes]))


def averaged(model: StreamVLN, decay: float):
    """An exponential moving average of `model`'s weights, `w_avg <- decay * w_avg + (1 - decay) * w`
    per update (the first update copies them; buffers stay the model's), or None for `decay` 0."""
    if decay == 0.0:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay)).eval()


PHASES = ("rollouts", "updates", "checks")  # `train.json`'s phase_minutes: collecting, training, held-out checks
# the settings a resumed run may change
RESUMABLE = ("resume", "out", "max_minutes", "logger", "workers", "threads", "device")


def resume_state(cfg: DictConfig, out: Path) -> dict:
    """What `train` saved in `out/resume.pt` after the run's last held-out check, for `resume: true`;
    the run's settings must be the saved ones, up to `RESUMABLE`."""
    path = out / "resume.pt"
    if not path.exists():
        raise ValueError(
            f"resume=true, but {path} does not exist: a run writes it after every held-out check and removes it "
            "when it ends; run without resume=true to start afresh"
        )
    state = torch.load(path, weights_only=True)
    saved, now = (
        {k: v for k, v in c.items() if k not in RESUMABLE} for c in (state["config"], OmegaConf.to_container(cfg))
    )
    changed = sorted(k for k in saved.keys() | now.keys() if saved.get(k) != now.get(k))
    if changed:
        raise ValueError(
            f"resume=true: {', '.join(f'{k}={now.get(k)!r} (saved {saved.get(k)!r})' for k in changed)} differ from "
            f"the run saved in {path}; only {', '.join(RESUMABLE)} may change"
        )
    return state


def dagger_tasks(cfg, episodes: list, picks, index: int, r: int, search: bool, grid: int) -> list[tuple]:
    """Round `r`'s rollout tasks of stage `index`: the picked training episodes, each with its own seed."""
    return [("rollout", episodes[i], cfg.beta, rollout_seed(cfg.seed, index, r, i), search, grid) for i in picks]


TRAINING_SIZES = ("bc_epochs", "dagger_rounds", "dagger_episodes", "dagger_steps")
STAGE_SETTINGS = ("success_distance", "max_steps", *TRAINING_SIZES)
STAGE_KEYS = ("style", "episodes", *STAGE_SETTINGS)


def stage_config(cfg: DictConfig, stage) -> DictConfig:
    """The run's config for one curriculum stage: its own `STAGE_SETTINGS` (radius and step limit of its
    rollouts and held-out checks, its behaviour cloning and DAgger sizes) where it sets them, the run's
    otherwise."""
    unknown = sorted(set(stage) - set(STAGE_KEYS))
    if unknown or "style" not in stage or "episodes" not in stage:
        raise ValueError(f"stages entry {dict(stage)}: needs style and episodes; valid keys: {', '.join(STAGE_KEYS)}")
    scfg = copy.deepcopy(cfg)
    for key in STAGE_SETTINGS:
        if stage.get(key) is not None:
            scfg[key] = stage[key]
    for key in TRAINING_SIZES:
        if scfg.get(key) is not None and float(scfg[key]) < 0:
            raise ValueError(f"stage {stage.style}: {key} must be >= 0, got {scfg[key]}")
    if float(scfg.success_distance) <= 0 or int(scfg.max_steps) < 1:
        raise ValueError(
            f"stage {stage.style}: success_distance must be > 0 and max_steps >= 1, "
            f"got {scfg.success_distance}, {scfg.max_steps}"
        )
    for key in ("teacher_stop", "dagger_stop"):
        if scfg.get(key) is not None and not 0 < float(scfg[key]) < float(scfg.success_distance):
            raise ValueError(
                f"stage {stage.style}: {key} must be in (0, success_distance={scfg.success_distance}), got {scfg[key]}"
            )
    return scfg


def overrides(cfg: DictConfig, key: str) -> dict:
    """The non-null entries of the config dict `key` (`vision`, `llm`, `model`: settings over the preset's;
    `env`: over `MiniWorldVLN`'s defaults)."""
    return {k: v for k, v in OmegaConf.to_container(cfg[key] or OmegaConf.create({})).items() if v is not None}


def worker_count(workers: int | str) -> int:
    """`workers` as a number: an int >= 1 as given; `auto`: every core but two (the training process and its
    GPU feed), at least one."""
    if workers == "auto":
        cores = os.cpu_count() or 1
        return cores - 2 if cores > 3 else 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1 or 'auto', got {workers!r}")
    return workers


STAGE_ENV = ("name", "max_steps", "success_distance", "image_size")  # the stage's and the model's, not the env group's


def env_settings(cfg: DictConfig) -> dict:
    """`MiniWorldVLN`'s settings from the config's `env` group (conf/env/miniworld.yaml), less those a stage
    (`max_steps`, `success_distance`) and the model (`image_size`) decide."""
    if cfg.env.name != "miniworld":
        raise ValueError(f"the zoo trainer rolls out in env=miniworld, got env={cfg.env.name!r}")
    return {k: v for k, v in OmegaConf.to_container(cfg.env, resolve=True).items() if k not in STAGE_ENV}


def recipe_model(cfg: DictConfig, seed: int, vision: dict | None = None) -> StreamVLN:
    """A fresh model of the recipe: the preset with the config's `vision`, `llm` and `model` settings
    (and `vision` entries over those)."""
    shapes = {"vision": {**overrides(cfg, "vision"), **(vision or {})}, "llm": overrides(cfg, "llm")}
    return StreamVLN.from_preset(cfg.preset, seed=seed, **shapes, **overrides(cfg, "model"))


def train(cfg: DictConfig, out: Path) -> dict:
    """Run the curriculum; the checkpoint and `train.json` in `out` are rewritten after every held-out
    check, with `resume.pt` (removed when the run ends), so an interrupted run keeps its last evaluated
    model and `resume: true` goes on from that check: it collects the rollouts again (seeded, and by the
    saved weights that acted), restores weights, optimiser, schedule and generators, and ends with the
    weights an uninterrupted run would have (on the same device and threads, within `max_minutes`)."""
    return TrainingRun(cfg, out).run()


class TrainingRun:
    """One run of `train`: the model, the generators, the report and what resuming needs."""

    def __init__(self, cfg: DictConfig, out: Path):
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(int(cfg.threads))
        self.cfg, self.out = cfg, out
        self.rng = np.random.default_rng(cfg.seed)
        self.start = time.time()
        self.deadline = self.start + 60 * float(cfg.max_minutes)  # this process's budget (a resumed run gets its own)
        device = str(cfg.device)
        procs = cfg.update_procs
        if isinstance(procs, bool) or not isinstance(procs, int) or procs < 1:
            raise ValueError(f"update_procs must be an int >= 1, got {procs!r}")
        if procs > 1 and device != "cpu":
            raise ValueError(f"update_procs > 1 shares updates out to CPU processes; got device={device!r} (use 1)")
        backend = overrides(cfg, "model")
        if cfg.init:  # fine-tune a checkpoint, with the preset's backend settings
            self.model = StreamVLN.from_pretrained(
                str(cfg.init), dtype="float32", **{**PRESETS[cfg.preset].get("model", {}), **backend}
            )
        else:
            self.model = recipe_model(cfg, cfg.seed)
        self.model.to(device)
        self.stage_cfgs = [stage_config(cfg, stage) for stage in cfg.stages]  # checked before any work
        self.decay = float(cfg.ema)
        if not 0.0 <= self.decay < 1.0:
            raise ValueError(f"ema must be in [0, 1) (0: off), got {self.decay}")
        if cfg.lm_last_layer not in LAST_LAYER:
            raise ValueError(f"lm_last_layer must be one of {LAST_LAYER}, got {cfg.lm_last_layer!r}")
        if not isinstance(cfg.memory_grad, bool):
            raise ValueError(f"memory_grad must be true or false, got {cfg.memory_grad!r}")
        self.state = resume_state(cfg, out) if cfg.resume else None
        self.logger, self.step = _logger(cfg, out), 0
        self.kept_state: dict = {}  # the weights last saved: a later stage starts from them
        self.trail: dict = {}  # per stage: the weights that acted in each round's rollouts, and its picked episodes
        self.report = {"stages": [], "config": OmegaConf.to_container(cfg)}
        self.spent = 0.0  # minutes of the processes this run resumed from
        self.phases = dict.fromkeys(PHASES, 0.0)  # minutes per part of the run (with the processes it resumed from)
        if self.state is not None:
            state = self.state
            self.kept_state.update(state["kept"])
            self.trail = state["trail"]
            self.step = state["step"]
            self.spent = state["report"]["minutes"]
            self.phases.update(state["report"].get("phase_minutes", {}))
            resumed = {"stage": state["stage"], "round": state["round"], "minutes": self.spent}
            self.report.update(stages=state["report"]["stages"], resumed=[*state["report"].get("resumed", []), resumed])

    @contextlib.contextmanager
    def timed(self, phase: str):
        begun = time.time()
        try:
            yield
        finally:
            self.phases[phase] += (time.time() - begun) / 60

    def log(self, row: dict) -> None:
        self.step += 1
        if self.logger is not None:
            self.logger.log(row, step=self.step)

    def checkpoint(self, index: int, style: str, rounds: list[dict], data: list[Rollout], policy, ema, optim) -> None:
        """Record the round; save `policy`'s weights when they are the ones to keep (`keep`: every
        round's, or the best held-out SR's so far, ties to the later round); save what resuming needs
        (with the trained model, its average `ema` and optimiser `optim`)."""
        cfg, out, report = self.cfg, self.out, self.report
        srs = [r["success"] for r in rounds]
        save = cfg.keep == "last" or srs[-1] >= max(srs)
        weights = {k: v.detach().clone() for k, v in policy.state_dict().items()}  # never changed in place
        if save:
            policy.save_pretrained(out, tower=f"stprune/siglip-{cfg.preset}")  # its settings in vision_config
            self.kept_state.clear()
            self.kept_state.update(weights)
        kept = len(rounds) - 1 if save else report["stages"][index]["kept_round"]
        samples = sum(len(r.calls) for r in data)
        report["stages"][index:] = [{"style": style, "samples": samples, "eval": rounds, "kept_round": kept}]
        report["minutes"] = self.spent + (time.time() - self.start) / 60
        report["phase_minutes"] = dict(self.phases)
        (out / "train.json").write_text(json.dumps(report, indent=2))
        parts = ", ".join(f"{k} {v:.1f}" for k, v in self.phases.items())
        print(
            f"{style}: round {len(rounds) - 1} SR {srs[-1]:.1f}, keeping round {kept} "
            f"({report['minutes']:.1f} min: {parts})",
            flush=True,
        )
        self.log({f"{style}/sr": srs[-1], f"{style}/spl": rounds[-1]["spl"]})
        self.trail[index]["policies"].append(weights)
        resume = {
            "stage": index,
            "round": len(rounds) - 1,
            "config": OmegaConf.to_container(cfg),
            "model": self.model.state_dict(),
            "ema": None if ema is None else ema.state_dict(),
            "optim": None if optim is None else [part.state_dict() for part in optim],
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "step": self.step,
            "report": report,
            "kept": self.kept_state,
            "trail": self.trail,
        }
        torch.save(resume, out / "resume.pt.tmp")
        (out / "resume.pt.tmp").replace(out / "resume.pt")  # whole or not at all

    def actor(self, weights: dict) -> StreamVLN:
        """A copy of the model with `weights` (the ones that acted in an earlier round's rollouts)."""
        acting = copy.deepcopy(self.model)
        acting.load_state_dict(weights)
        return acting.eval()

    def run(self) -> dict:
        replayed: list[Rollout] = []  # the earlier stages' rollouts, which later stages train on too (`replay`)
        try:
            for index, (stage, scfg) in enumerate(zip(self.cfg.stages, self.stage_cfgs)):
                data = self.run_stage(index, stage, scfg, replayed)
                if data is not None and self.cfg.replay:
                    replayed = data
            (self.out / "resume.pt").unlink(missing_ok=True)  # the run ended: nothing to resume
        finally:
            if self.logger is not None:
                self.logger.finish()
        return self.report

    def run_stage(self, index: int, stage, scfg: DictConfig, replayed: list[Rollout]) -> list[Rollout] | None:
        """Behaviour cloning and the DAgger rounds of one stage (those after the resumed check); returns the
        stage's rollouts, None when they are not needed again (a stage that ended before the resumed one)."""
        cfg, model, state, rng = self.cfg, self.model, self.state, self.rng
        # rounds this stage had checked before the run was resumed (None: none; inf: all, it ended)
        if state is None or index > state["stage"]:
            done = None
        else:
            done = math.inf if index < state["stage"] else state["round"]
        if done == math.inf and not cfg.replay:
            return None  # its rollouts are not needed again
        env = MiniWorldVLN(
            image_size=model.vision.config.image_size,
            success_distance=float(scfg.success_distance),
            max_steps=int(scfg.max_steps),
            **env_settings(cfg),
        )
        workers = Workers(worker_count(cfg.workers), env, scfg, int(cfg.threads))
        episodes = load_miniworld("train", int(stage.episodes), stage.style)
        search = stage.style == "goal"
        with self.timed("rollouts"):
            data = replayed + workers.map(
                None,
                [
                    ("rollout", e, 1.0, rollout_seed(cfg.seed, index, 0, i), search, model.grid)
                    for i, e in enumerate(episodes)
                ],
            )
        if done is not None:  # the rollouts of the rounds checked before, by the weights that acted in them
            past = self.trail[index]
            for r, picks in enumerate(past["picks"], start=1):
                weights = past["policies"][r - 1]
                with self.timed("rollouts"):
                    data += workers.map(
                        self.actor(weights), dagger_tasks(cfg, episodes, picks, index, r, search, model.grid)
                    )
        if done == math.inf:
            return data
        bc_steps = math.ceil(float(scfg.bc_epochs) * sum(len(r.calls) for r in data) / int(cfg.batch_size))
        rounds_steps = [int(scfg.dagger_steps)] * int(scfg.dagger_rounds)
        ema = averaged(model, self.decay)  # the stage's averaged weights (`ema`), or None
        policy = model if ema is None else ema.module  # what acts, is checked and is saved
        # one schedule for the stage; a stage without updates only collects its rollouts (for `replay`)
        optim = optimiser(model, cfg, bc_steps + sum(rounds_steps)) if bc_steps + sum(rounds_steps) else None
        skip = int(cfg.eval_skip)  # held-out episodes kept apart for the reported evaluations
        held_out = load_miniworld("val_unseen", skip + int(cfg.eval_episodes), stage.style)[skip:]
        if done is None:
            self.trail[index] = {"policies": [], "picks": []}
            ran = 0
            if optim is not None:
                with self.timed("updates"):
                    ran = fit(model, data, bc_steps, cfg, rng, self.log, self.deadline, optim, ema)
            with self.timed("checks"):
                rounds = [{**evaluate(policy, workers, held_out), "updates": ran}]  # round 0: behaviour cloning
            self.checkpoint(index, stage.style, rounds, data, policy, ema, optim)
        else:  # go on from the state after check `done`
            model.load_state_dict(state["model"])
            if ema is not None:
                ema.load_state_dict(state["ema"])
            for part, saved in zip(optim or (), state["optim"] or ()):
                part.load_state_dict(saved)
            rng.bit_generator.state = state["rng"]
            torch.set_rng_state(state["torch_rng"])
            rounds = self.report["stages"][index]["eval"]
            print(f"{stage.style}: resumed after round {done} ({self.spent:.1f} min before)", flush=True)
        collect_s = 0.0  # the last round's rollout time: no round starts that could not train after them
        for r, steps in enumerate(rounds_steps, start=1):
            if r <= (done or 0):
                continue
            if time.time() + collect_s > self.deadline:
                break
            begun = time.time()
            picks = np.sort(rng.choice(len(episodes), min(len(episodes), int(scfg.dagger_episodes)), replace=False))
            self.trail[index]["picks"].append(picks.tolist())
            with self.timed("rollouts"):
                data += workers.map(policy, dagger_tasks(cfg, episodes, picks, index, r, search, model.grid))
            collect_s = time.time() - begun
            with self.timed("updates"):
                ran = fit(model, data, steps, cfg, rng, self.log, self.deadline, optim, ema)
            with self.timed("checks"):
                rounds.append({**evaluate(policy, workers, held_out), "updates": ran})
            self.checkpoint(index, stage.style, rounds, data, policy, ema, optim)
        model.load_state_dict(self.kept_state)  # `keep: best`: the next stage goes on from the kept round
        return data


def _logger(cfg: DictConfig, out: Path):
    """A wandb run for `logger: wandb` (offline unless WANDB_MODE says otherwise), else None."""
    if cfg.logger.name == "none":
        return None
    if cfg.logger.name != "wandb":
        raise KeyError(f"unknown logger {cfg.logger.name!r}; valid names: none, wandb")
    import os

    import wandb

    mode = os.environ.get("WANDB_MODE", cfg.logger.mode)
    return wandb.init(project=cfg.logger.project, mode=mode, dir=str(out), name=out.name)

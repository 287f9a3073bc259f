"""Scale-out: `torchrun --nproc_per_node=N eval/run.py ...` shards episodes by rank.

Rank r evaluates `episodes[r::world]` and appends to `episodes.rank{r}.jsonl` in the shared run folder;
after a barrier rank 0 merges every shard (and any earlier `episodes.jsonl`) into `episodes.jsonl` in
dataset order and writes `summary.json`. A rerun resumes per rank from the merged file and its shard.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import signal
import sys
import threading
from pathlib import Path

import torch
import torch.distributed as dist

from .records import RunLog


def rank_and_world() -> tuple[int, int]:
    """`(RANK, WORLD_SIZE)` from the environment torchrun sets; `(0, 1)` for a plain run."""
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"RANK must be in [0, WORLD_SIZE) and WORLD_SIZE >= 1, got RANK={rank} WORLD_SIZE={world}")
    return rank, world


def shard(items: list, rank: int, world: int) -> list:
    """This rank's share, `items[rank::world]` (disjoint, covers everything, balanced to one item)."""
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"rank must be in [0, world) and world >= 1, got rank={rank} world={world}")
    return items[rank::world]


def init(world: int, backend: str | None = None) -> bool:
    """Join the process group when running under torchrun; returns whether this call created it."""
    if world == 1 or dist.is_initialized():
        return False
    dist.init_process_group(
        backend or ("nccl" if os.environ.get("LOCAL_RANK") and torch.cuda.is_available() else "gloo")
    )
    return True


def barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


@contextlib.contextmanager
def spawn_pool(n: int, initializer=None, initargs: tuple = ()):
    """A `multiprocessing` pool of `n` spawned processes (fresh interpreters: no forked OpenMP or CUDA
    state) that does not outlive its parent: while it is open, SIGTERM (`kill`, schedulers) raises
    `SystemExit` here, so leaving the block terminates the workers as Ctrl-C does; by default a killed
    parent left them computing their shards to the end."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _exit_on_signal) if main else None
    try:
        with multiprocessing.get_context("spawn").Pool(n, initializer, initargs) as pool:
            yield pool
    finally:
        if main:  # None: a handler set outside Python, which cannot be put back; the default then
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _exit_on_signal(signum, frame):
    sys.exit(128 + signum)


def merge_shards(folder: Path, order: list[str]) -> RunLog:
    """Fold every `episodes.rank*.jsonl` of `folder` into `episodes.jsonl` (first record per episode id
    wins, `order` first, unknown ids after) atomically, remove the shards and return the merged log."""
    folder = Path(folder)
    shards = sorted(folder.glob("episodes.rank*.jsonl"))
    records: dict[str, dict] = {}
    for log in [RunLog(folder)] + [RunLog(folder, name=p.name) for p in shards]:
        for r in log.records:
            records.setdefault(str(r["episode_id"]), r)
    rank_of = {eid: i for i, eid in enumerate(order)}
    ids = sorted(records, key=lambda e: (rank_of.get(e, len(order)), e))
    tmp = folder / "episodes.jsonl.tmp"
    tmp.write_text("".join(json.dumps(records[e], ensure_ascii=False) + "\n" for e in ids), encoding="utf-8")
    tmp.replace(folder / "episodes.jsonl")
    for p in shards:
        p.unlink()
    return RunLog(folder)

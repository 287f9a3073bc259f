"""Scale-out: worker processes on one machine, `torchrun` ranks across GPUs, and the thread policy.

On a CPU, `eval.workers` spawned processes run the episodes (`eval.loop`); under `torchrun
--nproc_per_node=N eval/run.py ...` rank r evaluates `episodes[r::world]`. Either way every process appends
its finished episodes to a shard `episodes.<name>.jsonl` in the run folder, and one process merges every shard
(and any earlier `episodes.jsonl`) into `episodes.jsonl` in dataset order before writing `summary.json`; a
rerun first merges what an interrupted run left, then resumes.

Thread policy (`thread_plan`): workers x threads never exceeds this process's cores; each process sets its
torch intra-op threads and the CPU renderer's once, at start-up (`set_threads`).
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

from .records import RunLog, shards_of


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


def cpu_cores() -> int:
    """The cores this process may run on (its CPU affinity, which containers and `taskset` narrow)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _count(value, name: str) -> int | str:
    if value == "auto":
        return value
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an int >= 1 or 'auto', got {value!r}")
    return value


def available_memory() -> int | None:
    """Bytes of memory available to new processes (`MemAvailable` of /proc/meminfo), None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def thread_plan(
    workers: int | str, threads: int | str, device: str = "cpu", local_world: int = 1, worker_bytes: int | None = None
) -> tuple[int, int]:
    """`(workers, threads)` for `eval.workers` / `eval.threads` on this machine. `auto` workers: one per core on a
    CPU, as many as the available memory holds when each needs `worker_bytes` (its own model copy), and one
    process per GPU (and per torchrun rank: the ranks are the workers); `auto` threads: the cores left to each
    worker. `local_world` processes (torchrun ranks) share the machine's cores. Raises when the product would
    exceed the cores, or when a GPU or torchrun run asks for more than one worker."""
    workers, threads = _count(workers, "eval.workers"), _count(threads, "eval.threads")
    cores = max(cpu_cores() // max(local_world, 1), 1)
    single = torch.device(device).type != "cpu" or local_world > 1
    if workers == "auto":
        workers = 1 if single else cores
        free = available_memory() if worker_bytes else None
        if free is not None:
            workers = max(min(workers, free // (2 * worker_bytes)), 1)  # headroom: activations, the renderer
    elif workers > 1 and single:
        raise ValueError(
            f"eval.workers={workers}: worker processes are for CPU runs; a GPU or torchrun run uses one process per "
            f"device (torchrun --nproc_per_node=N), so set eval.workers=1 or auto"
        )
    threads = max(cores // workers, 1) if threads == "auto" else threads
    if workers * threads > cores:
        raise ValueError(
            f"eval.workers x eval.threads = {workers} x {threads} exceeds the {cores} cores of this process; "
            f"lower either, or set eval.threads=auto"
        )
    return workers, threads


def set_threads(threads: int) -> None:
    """This process's torch intra-op threads and, unless the environment sets it, the CPU renderer's (Mesa's
    llvmpipe, `LP_NUM_THREADS`, read when a GL context is made). Call at start-up, before any rendering."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an int >= 1, got {threads!r}")
    torch.set_num_threads(threads)
    os.environ.setdefault("LP_NUM_THREADS", str(threads))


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
    """Fold every shard `episodes.<name>.jsonl` of `folder` into `episodes.jsonl` (first record per episode id
    wins, `order` first, unknown ids after) atomically, remove the shards and return the merged log."""
    folder = Path(folder)
    shards = shards_of(folder)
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

"""The experiment loop: `evaluate(cfg, out)` runs (or resumes) one evaluation; `eval/run.py` is its Hydra
entry point.

Each run folder (`${out_dir}/${run_group}/${run_name}`, `eval.paths`) holds the resolved `config.yaml`, `episodes.jsonl`
(one record per finished episode, durable, in dataset order) and `summary.json`. Rerunning a folder resumes
it. On a CPU, `eval.workers` spawned processes run the episodes, scene by scene, each appending to its own
shard that the run merges at the end (or, after an interruption, when it resumes). A job
that fails writes `failed.txt` in its folder; in a sweep the other jobs go on.
"""

from __future__ import annotations

import os
import platform
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from eval import distributed
from eval.datasets import Episode, load_dataset
from eval.distributed import rank_and_world, shard
from eval.envs import build_env
from eval.metrics import aggregate, episode_metrics
from eval.paths import ROOT, project_path
from eval.records import RunLog, shards_of
from models import backend_class
from pruners import build_pruner, list_pruners


def pruner_settings(name: str) -> dict:
    """The settings of `conf/pruner/<name>.yaml` without its name, resolved as in a run without an experiment
    (the in-LLM pruners' upstream layers)."""
    path = ROOT / "conf" / "pruner" / f"{name}.yaml"
    if not path.exists():
        raise FileNotFoundError(f"no pruner config {path}; valid pruners: {', '.join(list_pruners())}")
    settings = OmegaConf.to_container(OmegaConf.create({"pruner": OmegaConf.load(path)}), resolve=True)["pruner"]
    settings.pop("name", None)
    return settings


def model_settings(model_cfg: DictConfig) -> dict:
    """The `model` config group as a dict, null entries dropped: null means the checkpoint's or
    preset's own value (e.g. `spatial_pool`)."""
    return {k: v for k, v in OmegaConf.to_container(model_cfg, resolve=True).items() if v is not None}


def build_agent(cfg: DictConfig, device: str | None = None):
    """The backend with its pruner: from a checkpoint folder if given, else the seeded preset."""
    params = OmegaConf.to_container(cfg.pruner, resolve=True)
    pruner = build_pruner(params.pop("name"), ratio=cfg.ratio, keep=cfg.keep, seed=cfg.seed, **params)
    model = model_settings(cfg.model)
    name, preset, checkpoint = model.pop("name"), model.pop("preset", None), model.pop("checkpoint", None)
    dtype, device = model.pop("dtype"), device or model.pop("device")
    model.pop("device", None)
    if torch.device(device).type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"model.device={device}, but torch {torch.__version__} sees no CUDA device; use model.device=cpu"
        )
    cls = backend_class(name)
    if "vision_tower" in model and not checkpoint:
        raise ValueError("model.vision_tower names the tower of a checkpoint: set model.checkpoint too, or drop it")
    if checkpoint:
        return cls.from_pretrained(str(project_path(checkpoint)), pruner=pruner, dtype=dtype, device=device, **model)
    return cls.from_preset(preset, seed=cfg.seed, pruner=pruner, **model).to(device)


def run_episode(agent, env, episode: Episode) -> dict:
    """Roll out one episode; returns its record (ids, instruction, metrics, final position, steps,
    tokens, latency). Distances to the goal are geodesic where the env has `geodesic(p)`. Frames after the
    first are deferred (`VLNEnv.step`): the env renders the ones the agent reads, during its `act`, whose
    latency then includes them."""
    try:
        agent.reset(episode.instruction)
    except ValueError as err:
        raise ValueError(f"episode {episode.episode_id}: {err}") from None
    obs = env.reset(episode)
    positions, actions, latency, kept, kept_history = [env.position.copy()], [], [], [], []
    while not env.done:
        start = time.perf_counter()
        action = agent.act(obs)
        latency.append((time.perf_counter() - start) * 1e3)
        actions.append(int(action))
        call = agent.last_call
        kept.append(len(call.kept_current or []) or None if call else None)
        kept_history.append(len(call.kept_history or []) or None if call else None)
        obs = env.step(action, deferred=True)
        positions.append(env.position.copy())
    metrics = episode_metrics(
        np.stack(positions),
        episode.dense_reference,
        episode.goal,
        env.stop_called,
        env.success_distance,
        distance_to_goal=getattr(env, "geodesic", None),
    )
    return {
        "episode_id": episode.episode_id,
        "trajectory_id": episode.trajectory_id,
        "scene_id": episode.scene_id,
        "instruction": episode.instruction,
        **metrics,
        "final_position": positions[-1].tolist(),
        "actions": actions,
        "latency_ms": latency,
        "kept_current_tokens": kept,
        "kept_history_tokens": kept_history,
        "fallbacks": agent.end_episode(),
    }


def source_commit(root: Path) -> str:
    """The git commit of the code in `root` (`-dirty` with uncommitted changes to tracked files); in an export
    made by `git archive` (no `.git`), the commit that `.git_archival.txt` was filled in with; else `unknown`."""
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout.strip()
        status = ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"]
        dirty = bool(subprocess.run(status, capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "", False
    if commit:
        return commit + ("-dirty" if dirty else "")
    archival = root / ".git_archival.txt"
    if archival.exists():
        for line in archival.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "node" and re.fullmatch(r"[0-9a-f]{40}", value.strip()):
                return value.strip()
    return "unknown"


def run_info(device: str) -> dict:
    """What a result needs to be reproduced: versions, git commit, device and attention backend."""
    import transformers

    commit = source_commit(ROOT)
    dev = torch.device(device)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else (platform.processor() or platform.machine())
    return {
        "versions": {
            "torch": torch.__version__,
            "transformers": transformers.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "git_commit": commit,
        "device": f"{dev.type}: {name}",
        "attention": "sdpa (eager in the layer an attention-reading pruner uses)",
    }


def evaluate(cfg: DictConfig, out: Path) -> dict:
    """Run (or resume) the evaluation in `out`; returns the summary. On a CPU the episodes go to
    `eval.workers` processes; under torchrun each rank runs its shard of the episodes. Either way the
    records are merged in dataset order and one process writes the summary."""
    rank, world = rank_and_world()
    created = distributed.init(world)
    try:
        return _evaluate(cfg, Path(out), rank, world)
    finally:
        if created:
            distributed.barrier()
            torch.distributed.destroy_process_group()


def env_settings(cfg: DictConfig, agent) -> dict:
    """The `env` config group as `build_env` takes it: frames at the model's input size unless the env sets one."""
    env_cfg = OmegaConf.to_container(cfg.env, resolve=True)
    if "image_size" in env_cfg and env_cfg["image_size"] is None:
        env_cfg["image_size"] = int(agent.vision.config.image_size)
    return env_cfg


def setup(cfg: DictConfig, device: str):
    """The agent and the environment of a run."""
    agent = build_agent(cfg, device)
    env_cfg = env_settings(cfg, agent)
    return agent, build_env(env_cfg.pop("name"), **env_cfg)


def checkpoint_bytes(cfg: DictConfig) -> int | None:
    """Bytes of the model's weight files (what each worker process loads), None for a preset."""
    checkpoint = cfg.model.get("checkpoint")
    if not checkpoint:
        return None
    folder = project_path(checkpoint)
    return sum(p.stat().st_size for p in folder.glob("*.safetensors")) or None


def scene_chunks(episodes: list[Episode], workers: int) -> list[list[Episode]]:
    """Consecutive episodes of one scene, at most ~1/4 of a worker's share each: a worker builds a scene once
    per chunk, and the chunks balance the workers."""
    cap = max(1, -(-len(episodes) // (4 * workers)))
    chunks: list[list[Episode]] = []
    for episode in episodes:
        last = chunks[-1] if chunks else None
        if last and last[-1].scene_id == episode.scene_id and len(last) < cap:
            last.append(episode)
        else:
            chunks.append([episode])
    return chunks


RESULT_KEYS = ("model", "pruner", "ratio", "keep", "seed", "dataset", "env")  # what decides an episode's record


def changed_settings(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """`key: saved -> current` for every setting of `RESULT_KEYS` (nested keys dotted) that differs."""
    out = []
    for key in sorted(set(saved) | set(current)):
        if not prefix and key not in RESULT_KEYS:
            continue
        a, b, name = saved.get(key, "<unset>"), current.get(key, "<unset>"), f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out += changed_settings(a, b, f"{name}.")
        elif a != b:
            out.append(f"{name}: {a!r} -> {b!r}")
    return out


def check_resume(cfg: DictConfig, out: Path, remove: bool = True) -> None:
    """Refuse to resume `out` under settings that change results (`RESULT_KEYS`): its records would mix two
    experiments in one summary. `start_over=true` removes (with `remove`) the folder's records and summary."""
    records = [out / "episodes.jsonl", out / "summary.json", *shards_of(out)]
    if cfg.get("start_over"):
        for path in records if remove else []:
            path.unlink(missing_ok=True)
        return
    saved_path = out / "config.yaml"
    if not saved_path.exists() or not any(p.exists() for p in records):
        return
    saved = OmegaConf.to_container(OmegaConf.load(saved_path), resolve=False)
    changed = changed_settings(saved, OmegaConf.to_container(cfg, resolve=True))
    if changed:
        raise ValueError(
            f"{out} holds episodes of another configuration ({'; '.join(changed[:6])}"
            f"{'; ...' if len(changed) > 6 else ''}); use another out_dir, or start_over=true to discard them"
        )


def _evaluate(cfg: DictConfig, out: Path, rank: int, world: int) -> dict:
    limit = cfg.limit
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ValueError(f"limit must be null (every episode) or an int >= 1, got {limit!r}")
    out.mkdir(parents=True, exist_ok=True)
    check_resume(cfg, out, remove=rank == 0)
    distributed.barrier()  # rank 0 has removed what start_over discards
    episodes = load_dataset(cfg.dataset)
    if limit is not None:
        episodes = episodes[:limit]
    order = [e.episode_id for e in episodes]
    device = str(cfg.model.device)
    if world > 1 and device == "cuda":
        device = f"cuda:{os.environ.get('LOCAL_RANK', rank)}"
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world))
    workers, threads = distributed.thread_plan(
        cfg.eval.workers, cfg.eval.threads, device, local_world, checkpoint_bytes(cfg)
    )
    distributed.set_threads(threads)
    if rank == 0:
        OmegaConf.save(cfg, out / "config.yaml", resolve=True)
    if world == 1 and shards_of(out):  # what an interrupted parallel run left
        distributed.merge_shards(out, order)
    torch.manual_seed(cfg.seed)
    log = RunLog(out) if world == 1 else RunLog(out, name=f"episodes.rank{rank}.jsonl")
    done = log.done_ids() | (RunLog(out).done_ids() if world > 1 else set())
    pending = [e for e in shard(episodes, rank, world) if e.episode_id not in done]
    chunks = scene_chunks(pending, workers)
    workers = min(workers, max(len(chunks), 1))
    agent = build_agent(cfg, device)  # in this process also for parallel runs: a bad config fails here, once
    env_cfg = env_settings(cfg, agent)
    image_size = env_cfg.get("image_size")
    info = {"pruner": cfg.pruner.name, "ratio": cfg.ratio, "model": cfg.model.name, "dataset": cfg.dataset.name}
    info.update(run_info(device), world_size=world, workers=workers, threads=threads, image_size=image_size)
    logger = make_logger(cfg, out, info) if rank == 0 else None
    try:
        from tqdm import tqdm

        total = len(shard(episodes, rank, world))
        desc = f"{cfg.pruner.name} r{cfg.ratio}"
        bar = tqdm(total=total, initial=total - len(pending), desc=desc, unit="ep", disable=rank > 0)
        records = list(log.records)
        if workers == 1:
            env = build_env(env_cfg.pop("name"), **env_cfg)
            finished = ([run_episode(agent, env, e)] for e in pending)
        else:
            del agent  # each worker builds its own agent and env
            finished = _parallel(cfg, device, workers, out, chunks)
        for batch in finished:
            for record in batch:
                if workers == 1:
                    log.append(record)
                records.append(record)
                bar.update(1)
                if logger is not None:
                    logger.log(_scalars(record))
            sr, spl = (100 * np.mean([r[k] for r in records]) for k in ("success", "spl"))
            bar.set_postfix(SR=f"{sr:.1f}", SPL=f"{spl:.1f}")
        bar.close()
        distributed.barrier()
        if rank > 0:
            return {**aggregate(log.records), **info}
        if world > 1 or shards_of(out):
            log = distributed.merge_shards(out, order)
        summary = log.write_summary(**info)
        if logger is not None:
            _log_results(logger, log.records, summary)
        return summary
    finally:
        if logger is not None:
            logger.finish()


def _parallel(cfg: DictConfig, device: str, workers: int, out: Path, chunks: list[list[Episode]]):
    """The records of `chunks`, a chunk at a time as `workers` spawned processes (this process's thread count
    and the run's agent and env each) finish them; every worker also appends its records to its own shard in
    `out`."""
    settings = OmegaConf.to_container(cfg, resolve=True)
    threads = torch.get_num_threads()
    with distributed.spawn_pool(workers, _worker_start, (settings, device, threads, str(out))) as pool:
        yield from pool.imap_unordered(_worker_run, chunks)


_WORKER: dict = {}


def _worker_start(settings: dict, device: str, threads: int, out: str) -> None:
    distributed.set_threads(threads)
    cfg = OmegaConf.create(settings)
    torch.manual_seed(cfg.seed)
    agent, env = setup(cfg, device)
    _WORKER.update(agent=agent, env=env, log=RunLog(out, name=f"episodes.worker{os.getpid()}.jsonl"))


def _worker_run(chunk: list[Episode]) -> list[dict]:
    records = []
    for episode in chunk:
        records.append(run_episode(_WORKER["agent"], _WORKER["env"], episode))
        _WORKER["log"].append(records[-1])
    return records


def _scalars(record: dict) -> dict:
    """The numbers of an episode record (metrics, mean latency, mean kept tokens) for a logger."""
    row = {k: float(v) for k, v in record.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    for key in ("latency_ms", "kept_current_tokens", "kept_history_tokens"):
        values = [v for v in record.get(key) or [] if v is not None]
        if values:
            row[f"mean_{key}"] = float(np.mean(values))
    return row


def _log_results(logger, records: list[dict], summary: dict) -> None:
    import wandb

    rows = [_scalars(r) for r in records]
    columns = ["episode_id", "instruction", *sorted({k for r in rows for k in r})]
    table = wandb.Table(columns=columns)
    for rec, row in zip(records, rows):
        table.add_data(str(rec["episode_id"]), rec.get("instruction", ""), *[row.get(c) for c in columns[2:]])
    logger.log({"episodes": table})
    logger.summary.update({k: v for k, v in summary.items() if isinstance(v, (int, float, str))})


def make_logger(cfg: DictConfig, out: Path, info: dict | None = None):
    """A wandb run (offline unless WANDB_MODE says otherwise) for `logger=wandb`, else None."""
    if cfg.logger.name == "none":
        return None
    if cfg.logger.name != "wandb":
        raise KeyError(f"unknown logger {cfg.logger.name!r}; valid names: none, wandb")
    import wandb

    return wandb.init(
        project=cfg.logger.project,
        mode=os.environ.get("WANDB_MODE", cfg.logger.mode),
        dir=str(out),
        name=out.name,
        config={**OmegaConf.to_container(cfg, resolve=True), "run_info": info or {}},
        reinit="finish_previous",
    )

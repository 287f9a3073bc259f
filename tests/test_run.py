"""The Hydra app: composed configs, resume, sweeps with a failing job, clear errors for bad options."""

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from eval.datasets import load_dataset
from eval.episode import Episode
from eval.loop import evaluate

ROOT = Path(__file__).resolve().parents[1]


def config(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(
            config_name="config",
            overrides=[
                "limit=3",
                "env=kinematic",
                "dataset=r2r_sample",
                "logger=none",
                "model.checkpoint=null",
                "eval.workers=1",
                *overrides,
            ],
        )


@pytest.mark.slow
def test_every_group_option_composes():
    for group in ("model", "pruner", "dataset", "env", "logger"):
        for option in sorted(p.stem for p in (ROOT / "conf" / group).glob("*.yaml")):
            cfg = config(f"{group}={option}")
            assert cfg[group].name == option


def test_the_default_is_the_embedded_miniworld_benchmark():
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config")
    assert (cfg.env.name, cfg.dataset.name, cfg.model.name, cfg.pruner.name, cfg.logger.name) == (
        "miniworld",
        "miniworld_goal",
        "streamvln",
        "ours",
        "wandb",
    )
    assert cfg.logger.mode == "offline"
    assert cfg.model.checkpoint == "zoo/streamvln_zoo_miniworld" and (ROOT / cfg.model.checkpoint).is_dir()
    assert cfg.dataset.count == 300


def test_the_env_takes_its_protocol_from_the_dataset_and_its_frame_size_from_the_model(tmp_path, monkeypatch):
    goal = config("dataset=miniworld_goal")
    assert (goal.env.success_distance, goal.env.max_steps) == (1.0, 120)
    assert (config().env.success_distance, config().env.max_steps) == (3.0, 500)  # r2r_sample: VLN-CE's
    assert config("dataset=miniworld_goal", "env.success_distance=2.5").env.success_distance == 2.5
    import eval.loop

    built = {}

    def capture(name, **kwargs):
        built.update(kwargs)
        raise RuntimeError("stop here")

    monkeypatch.setattr(eval.loop, "build_env", capture)
    with pytest.raises(RuntimeError, match="stop here"):
        evaluate(config("model.preset=tiny"), tmp_path)
    assert built["image_size"] == 384  # the tiny preset's SigLIP input
    with pytest.raises(RuntimeError, match="stop here"):
        evaluate(config("env.image_size=96"), tmp_path / "b")
    assert built["image_size"] == 96


def test_run_writes_records_and_resumes(tmp_path):
    cfg = config("pruner=ours", "ratio=0.9", "model.max_new_tokens=4")
    summary = evaluate(cfg, tmp_path)
    assert summary["episodes"] == 3 and summary["pruner"] == "ours" and 0 <= summary["spl"] <= 100
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    assert rec["episode_id"] == "1" and rec["instruction"].startswith("Exit the bedroom")
    assert len(rec["latency_ms"]) == rec["steps_taken"] and {"ndtw", "spl", "oracle_success"} <= set(rec)
    assert len(rec["actions"]) == rec["steps_taken"] and set(rec["actions"]) <= {0, 1, 2, 3}
    assert (tmp_path / "config.yaml").is_file()
    again = evaluate(config("pruner=ours", "ratio=0.9", "limit=4", "model.max_new_tokens=4"), tmp_path)
    assert again["episodes"] == 4 and len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 4


@pytest.mark.slow
def test_sweep_isolates_a_failing_job(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "eval" / "run.py"),
        "-m",
        "pruner=ours,none",
        "ratio=0.9,1.0",
        "limit=1",
        "model.max_new_tokens=2",
        "logger=none",
        f"out_dir={tmp_path}",
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    (sweep,) = (tmp_path / "multirun").iterdir()  # a sweep of its own: <time>/<pruner>_r<ratio>
    assert json.loads((sweep / "ours_r0.9" / "summary.json").read_text())["episodes"] == 1
    assert json.loads((sweep / "none_r0.9" / "summary.json").read_text())["episodes"] == 1
    assert "ratio must be in [0, 1)" in (sweep / "ours_r1.0" / "failed.txt").read_text()


@pytest.mark.slow
def test_unknown_option_lists_the_valid_ones(tmp_path):
    cmd = [sys.executable, str(ROOT / "eval" / "run.py"), "pruner=nope", f"out_dir={tmp_path}"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert res.returncode != 0 and "Available options" in res.stderr and "divprune" in res.stderr


@pytest.mark.parametrize(
    "override, match", [("ratio=1.5", r"ratio must be in \[0, 1\)"), ("env.max_steps=0", "max_steps")]
)
def test_bad_values_fail_at_start(tmp_path, override, match):
    with pytest.raises(ValueError, match=match):
        evaluate(config(override), tmp_path)


def test_summary_records_versions_commit_and_device(tmp_path):
    summary = evaluate(config("limit=1", "model.max_new_tokens=2"), tmp_path)
    assert set(summary["versions"]) == {"torch", "transformers", "numpy", "python"}
    assert summary["device"].startswith("cpu") and summary["world_size"] == 1
    assert summary["image_size"] == 384  # env.image_size null: the tiny preset's input size
    assert len(summary["git_commit"].split("-")[0]) in (40, 7) or summary["git_commit"] == "unknown"
    rec = json.loads((tmp_path / "episodes.jsonl").read_text())
    assert rec["kept_current_tokens"] == [72] * rec["steps_taken"]


def test_wandb_logger_runs_offline_and_finishes(tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)
    summary = evaluate(config("limit=1", "logger=wandb", "model.max_new_tokens=2"), tmp_path)
    import wandb

    assert wandb.run is None  # finished
    (run_dir,) = (tmp_path / "wandb").glob("offline-run-*")
    assert (run_dir / f"run-{run_dir.name.split('-')[-1]}.wandb").is_file()
    assert summary["episodes"] == 1


def test_geodesic_distance_is_used_where_the_env_has_one():
    from eval.loop import run_episode

    class Env:
        success_distance, stop_called, done = 3.0, True, True
        position = np.zeros(3)

        def reset(self, episode):
            return None

        def geodesic(self, p):
            return 10.0

    class Agent:
        def reset(self, instruction):
            pass

        def end_episode(self):
            return {}

    ep = load_dataset(config().dataset)[0]
    rec = run_episode(Agent(), Env(), ep)
    assert rec["navigation_error"] == 10.0 and rec["start_goal_distance"] == 10.0 and rec["success"] == 0.0
    assert rec["final_position"] == [0.0, 0.0, 0.0]


@pytest.mark.slow
def test_torchrun_shards_episodes_and_rank0_merges(tmp_path):
    single = evaluate(config("limit=5", "model.max_new_tokens=2"), tmp_path / "single")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        str(ROOT / "eval" / "run.py"),
        "env=kinematic",
        "dataset=r2r_sample",
        "logger=none",
        "limit=5",
        "model.max_new_tokens=2",
        "model.checkpoint=null",
        f"out_dir={tmp_path / 'multi'}",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    folder = tmp_path / "multi" / "r2r_sample-kinematic" / "streamvln-preset-tiny" / "ours_r0.9"
    merged = [json.loads(x) for x in (folder / "episodes.jsonl").read_text().splitlines()]
    alone = [json.loads(x) for x in (tmp_path / "single" / "episodes.jsonl").read_text().splitlines()]
    assert not list(folder.glob("episodes.rank*.jsonl"))
    assert [r["episode_id"] for r in merged] == [r["episode_id"] for r in alone]
    for a, b in zip(merged, alone):
        assert {k: v for k, v in a.items() if k != "latency_ms"} == {k: v for k, v in b.items() if k != "latency_ms"}
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["episodes"] == 5 and summary["spl"] == single["spl"]


def test_slurm_launcher_config_composes():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="pip install hydra-submitit-launcher")
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu", "pruner=divprune", "ratio=0.8"],
            return_hydra_config=True,
        )
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher") and launcher.partition == "gpu"
    assert launcher.gpus_per_node == 1 and launcher.name == "stprune_divprune_r0.8"


def test_null_backend_settings_take_the_checkpoints_or_presets_own(tmp_path):
    from eval.loop import build_agent
    from models.streamvln import StreamVLN

    StreamVLN.from_preset("zoo_miniworld").save_pretrained(tmp_path, tower="stprune/siglip-zoo_miniworld")
    from_ckpt = build_agent(config(f"model.checkpoint={tmp_path}", "pruner=none"))
    zoo, tiny = (build_agent(config(f"model.preset={p}", "pruner=none")) for p in ("zoo_miniworld", "tiny"))
    assert (from_ckpt.spatial_pool, zoo.spatial_pool, tiny.spatial_pool) == ("none", "none", "bilinear")
    assert (from_ckpt.window_size, zoo.window_size, tiny.window_size) == (4, 4, 32)
    assert build_agent(config("model.spatial_pool=none", "pruner=none")).spatial_pool == "none"
    with pytest.raises(ValueError, match="model.vision_tower names the tower of a checkpoint"):
        build_agent(config("model.checkpoint=null", "model.vision_tower=/towers/siglip", "pruner=none"))


def test_the_source_commit_comes_from_git_or_from_an_archive_export(tmp_path):
    from eval.loop import source_commit
    from eval.paths import ROOT

    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?", source_commit(ROOT))
    assert source_commit(tmp_path) == "unknown"  # neither a repository nor an export
    (tmp_path / ".git_archival.txt").write_text("node: $Format:%H$\n")  # not filled in: not from git archive
    assert source_commit(tmp_path) == "unknown"
    (tmp_path / ".git_archival.txt").write_text("node: " + "ab12" * 10 + "\n")
    assert source_commit(tmp_path) == "ab12" * 10


def _records(folder: Path) -> list[dict]:
    """A run's episode records without the wall-clock latencies."""
    lines = (folder / "episodes.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k != "latency_ms"} for x in lines]


@pytest.mark.slow
def test_parallel_workers_give_the_sequential_records_on_the_main_job(tmp_path):
    from rendering import skip_unless_miniworld_renders

    from eval import distributed

    skip_unless_miniworld_renders()
    main = ["dataset=miniworld_goal", "env=miniworld", "model.checkpoint=zoo/streamvln_zoo_miniworld", "limit=7"]
    alone = evaluate(config(*main), tmp_path / "one")
    both = evaluate(config(*main, "eval.workers=2"), tmp_path / "two")
    assert _records(tmp_path / "two") == _records(tmp_path / "one")  # in dataset order, action for action
    cores = distributed.cpu_cores()
    assert (alone["workers"], alone["threads"], both["workers"], both["threads"]) == (1, cores, 2, max(cores // 2, 1))
    assert both["spl"] == alone["spl"] and both["episodes"] == 7
    assert not list((tmp_path / "two").glob("episodes.*.jsonl"))  # the workers' shards are merged


@pytest.mark.slow
def test_a_killed_parallel_run_resumes_to_the_sequential_records(tmp_path):
    settings = ["limit=6", "model.max_new_tokens=2", "env.max_steps=40"]
    evaluate(config(*settings), tmp_path / "one")
    cmd = [sys.executable, str(ROOT / "eval" / "run.py"), "env=kinematic", "dataset=r2r_sample", "logger=none"]
    cmd += ["model.checkpoint=null", *settings, "eval.workers=2", f"out_dir={tmp_path / 'two'}"]
    run = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    folder, deadline = (
        tmp_path / "two" / "r2r_sample-kinematic" / "streamvln-preset-tiny" / "ours_r0.9",
        time.time() + 300,
    )
    while time.time() < deadline and not any(p.read_text().strip() for p in folder.glob("episodes.*.jsonl")):
        time.sleep(0.2)
    run.send_signal(signal.SIGTERM)
    assert run.wait(timeout=60) != 0
    shards = list(folder.glob("episodes.*.jsonl"))
    assert shards and not (folder / "summary.json").exists()
    assert 1 <= sum(len(p.read_text().splitlines()) for p in shards) < 6
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert _records(folder) == _records(tmp_path / "one")
    assert json.loads((folder / "summary.json").read_text())["episodes"] == 6


@pytest.mark.parametrize(
    "workers, threads, match",
    [(0, "auto", "eval.workers must be an int >= 1 or 'auto', got 0"), ("2", 1, "eval.workers"), (2, 2, "exceeds")],
)
def test_worker_and_thread_counts_are_checked(workers, threads, match, monkeypatch):
    from eval import distributed

    monkeypatch.setattr(distributed, "cpu_cores", lambda: 2)
    with pytest.raises(ValueError, match=match):
        distributed.thread_plan(workers, threads)


def test_the_thread_plan_never_oversubscribes(monkeypatch):
    from eval import distributed

    monkeypatch.setattr(distributed, "cpu_cores", lambda: 8)
    monkeypatch.setattr(distributed, "available_memory", lambda: 10 * 2**30)
    assert distributed.thread_plan("auto", "auto") == (8, 1)
    assert distributed.thread_plan(2, "auto") == (2, 4)
    assert distributed.thread_plan("auto", "auto", worker_bytes=2 * 2**30) == (2, 4)  # 2 copies of 2 x 2 GiB fit
    assert distributed.thread_plan("auto", "auto", device="cuda") == (1, 8)
    assert distributed.thread_plan("auto", "auto", local_world=4) == (1, 2)  # torchrun: 4 ranks share 8 cores
    with pytest.raises(ValueError, match="one process per device"):
        distributed.thread_plan(2, 1, device="cuda")


def test_scene_chunks_keep_a_scene_together_and_balance_the_workers():
    from eval.loop import scene_chunks

    eps = [
        Episode(str(i), str(i), f"s{i // 4}", "go", [0, 0, 0], [0, 0, 0, 1], [0, 0, 0], [[0, 0, 0]]) for i in range(12)
    ]
    chunks = scene_chunks(eps, workers=1)  # at most 3 a chunk
    assert [[e.episode_id for e in c] for c in chunks] == [["0", "1", "2"], ["3"], ["4", "5", "6"], ["7"],
                                                           ["8", "9", "10"], ["11"]]  # fmt: skip
    assert len(scene_chunks(eps, workers=8)) == 12


@pytest.mark.parametrize("limit", [-1, 0, "abc", 1.5, True])
def test_a_bad_limit_is_named(tmp_path, limit):
    with pytest.raises(ValueError, match=f"limit must be null .every episode. or an int >= 1, got {limit!r}"):
        evaluate(config(f"limit={limit}"), tmp_path)


def test_a_resume_under_other_settings_is_refused_unless_starting_over(tmp_path):
    short = ["limit=1", "model.max_new_tokens=2", "env.max_steps=5"]
    evaluate(config(*short), tmp_path)
    assert evaluate(config(*short[1:], "limit=2"), tmp_path)["episodes"] == 2  # more episodes: a resume
    for override, diff in [("pruner=divprune", "pruner.name: 'ours' -> 'divprune'"), ("ratio=0.8", "ratio: 0.9 -> 0.8"),
                           ("model.preset=small", "model.preset: 'tiny' -> 'small'"), ("seed=3", "seed: 0 -> 3")]:  # fmt: skip
        with pytest.raises(ValueError, match=re.escape(diff) + ".*use another out_dir, or start_over=true"):
            evaluate(config(*short, override), tmp_path)
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 2  # nothing was lost or mixed in
    again = evaluate(config(*short, "seed=3", "start_over=true"), tmp_path)
    assert again["episodes"] == 1 and "seed: 3" in (tmp_path / "config.yaml").read_text()


@pytest.mark.slow
def test_a_bad_single_run_prints_one_error_line(tmp_path):
    cmd = [sys.executable, str(ROOT / "eval" / "run.py"), "ratio=1.5", "logger=none", f"out_dir={tmp_path}"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    lines = [x for x in res.stderr.splitlines() if x.strip()]
    assert res.returncode == 1 and lines[-1].startswith("error: ValueError: ratio must be in [0, 1), got 1.5")
    assert not any("Traceback" in x for x in lines)
    (failed,) = tmp_path.rglob("ours_r1.5/failed.txt")
    assert "Traceback" in failed.read_text()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")
def test_cuda_on_a_cpu_only_machine_says_so(tmp_path):
    with pytest.raises(ValueError, match="model.device=cuda, but torch .* sees no CUDA device; use model.device=cpu"):
        evaluate(config("model.device=cuda"), tmp_path)


def test_run_folders_are_named_by_everything_that_changes_results():
    import eval.paths  # noqa: F401  (registers the resolvers, as eval/run.py does)

    def folder(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose(config_name="config", overrides=list(overrides))
        return f"{cfg.run_group}/{cfg.run_name}"

    readme = [  # the README's commands, one after another: never one folder
        folder("pruner=ours", "ratio=0.9"),
        folder(
            "env=habitat",
            "dataset=r2r",
            "model.checkpoint=/ckpt/StreamVLN_Video_qwen_1.5_r2r_rxr_envdrop_scalevln",
            "pruner=ours",
            "ratio=0.9",
        ),
        folder(
            "model=navila",
            "env=habitat",
            "dataset=rxr",
            "model.checkpoint=/ckpt/navila-llama3-8b-8f",
            "pruner=ours",
            "ratio=0.9",
        ),
        folder(
            "model=navila",
            "env=habitat",
            "dataset=r2r",
            "model.checkpoint=/ckpt/navila-llama3-8b-8f",
            "pruner=ours",
            "ratio=0.9",
        ),
    ]
    assert readme[0] == "miniworld_goal-val_unseen-miniworld/streamvln-streamvln_zoo_miniworld/ours_r0.9"
    assert readme[2] == "rxr-val_unseen-habitat/navila-navila-llama3-8b-8f/ours_r0.9"
    assert len(set(readme)) == 4
    assert (
        folder("keep=72").endswith("/ours_k72")
        and folder("model.checkpoint=null").split("/")[1] == "streamvln-preset-tiny"
    )
    assert folder("dataset.split=val_seen") != readme[0] and folder("pruner=divprune").endswith("/divprune_r0.9")


def test_the_navila_recipes_are_the_authors_protocol():
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        rxr = compose(config_name="config", overrides=["+experiment=navila_rxr"])
        r2r = compose(config_name="config", overrides=["+experiment=navila_r2r"])
        vlnce = compose(config_name="config", overrides=["dataset=rxr"])
    assert (rxr.model.name, rxr.model.dtype, rxr.env.name, list(rxr.dataset.languages)) == (
        "navila",
        "float16",
        "habitat",
        ["en-US"],
    )
    assert (r2r.dataset.name, r2r.model.dtype) == ("r2r", "float16")
    assert list(vlnce.dataset.languages) == ["en-US", "en-IN"]  # VLN-CE's English set where VLN-CE is the reference

"""Registries and configs agree: every backend, env, dataset loader and experiment has its config file and
every config file its registry entry; registries refuse duplicates and name the valid entries."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from eval.datasets import DATASETS, list_datasets, load_dataset, register_dataset
from eval.envs import ENVS, VLNEnv, build_env, list_envs, register_env
from models import Backend, backend_class, build_backend, list_backends, register_backend
from zoo.trainer import worker_count

CONF = Path(__file__).resolve().parents[1] / "conf"
TRAINER_EXPERIMENTS = {"zoo_train_gpu"}  # experiments of conf/train_zoo.yaml; the others are of conf/config.yaml


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def test_backends_and_envs_are_exactly_their_config_files():
    assert list_backends() == options("model")
    assert list_envs() == options("env")


@pytest.mark.parametrize("dataset", options("dataset"))
def test_every_dataset_config_names_a_registered_loader(dataset):
    cfg = OmegaConf.load(CONF / "dataset" / f"{dataset}.yaml")
    assert cfg.name == dataset and (cfg.get("loader") or cfg.name) in list_datasets()


@pytest.mark.parametrize("experiment", options("experiment"))
def test_every_experiment_composes(experiment):
    primary = "train_zoo" if experiment in TRAINER_EXPERIMENTS else "config"
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(primary, overrides=[f"+experiment={experiment}"])
    OmegaConf.to_container(cfg, resolve=True)  # every interpolation resolves
    if experiment.startswith("navila_"):  # a released checkpoint on a GPU, on the real data
        assert (cfg.model.name, cfg.env.name, cfg.model.device) == ("navila", "habitat", "cuda")
    elif primary == "config":
        assert cfg.model.checkpoint == "zoo/streamvln_zoo_miniworld" and cfg.dataset.name == "miniworld_goal"
    else:
        assert (cfg.device, cfg.workers) == ("cuda", "auto")


@pytest.mark.parametrize("name", list_backends())
def test_every_backend_is_a_backend_and_records_its_calls(name):
    cls = backend_class(name)
    assert issubclass(cls, Backend) and cls.name == name
    m = build_backend(name, max_new_tokens=2)
    m.reset("go to the door.")
    assert m.last_call is None and m.act(torch.zeros(40, 40, 3, dtype=torch.uint8).numpy()) in (0, 1, 2, 3)
    call = m.last_call
    assert call.step == 0 and call.ms > 0 and call.prompt_tokens > call.num_frames * m.llm_tokens_per_frame(False) > 0


def test_registries_refuse_duplicates_and_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match="'streamvln' is already registered"):
        register_backend("streamvln")(backend_class("streamvln"))
    with pytest.raises(TypeError, match="register_backend.*takes a models.base.Backend subclass"):
        register_backend("mine")(object)
    with pytest.raises(KeyError, match="unknown backend 'streamvnl'; valid names: navila, streamvln"):
        backend_class("streamvnl")
    with pytest.raises(ValueError, match="'miniworld' is already registered"):
        register_env("miniworld")(ENVS["miniworld"])
    with pytest.raises(TypeError, match="register_env.*takes a eval.envs.base.VLNEnv subclass"):
        register_env("mine")(dict)
    with pytest.raises(KeyError, match="unknown env 'habitat-lab'; valid names: habitat, kinematic, miniworld"):
        build_env("habitat-lab")
    with pytest.raises(ValueError, match="'r2r' is already registered"):
        register_dataset("r2r")(DATASETS["r2r"])
    with pytest.raises(KeyError, match="unknown loader 'r3r'; valid loaders: miniworld, r2r, rxr, vlnce_file"):
        load_dataset({"name": "mine", "loader": "r3r"})
    assert issubclass(ENVS["kinematic"], VLNEnv)


def test_a_registered_dataset_loader_is_found_by_its_config(monkeypatch):
    monkeypatch.setitem(DATASETS, "fixed", lambda cfg: [cfg["count"]])
    assert load_dataset({"name": "mine", "loader": "fixed", "count": 3}) == [3]
    assert load_dataset({"name": "fixed", "count": 4}) == [4]  # no loader: the config's name


def test_trainer_workers_auto_leaves_two_cores(monkeypatch):
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert (worker_count("auto"), worker_count(3)) == (14, 3)
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert worker_count("auto") == 1
    for bad in (0, "two", True):
        with pytest.raises(ValueError, match="workers must be an int >= 1 or 'auto'"):
            worker_count(bad)

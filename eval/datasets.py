"""Datasets: VLN-CE episode readers (R2R `R2R_VLNCE_v1-3_preprocessed`, RxR `RxR_VLNCE_v0`, plain or gzipped
JSON, with the `_gt` files: dense reference locations for nDTW) and the dataset loader registry.

A dataset config (`conf/dataset/<name>.yaml`) names its loader in `loader` (default: its `name`);
`load_dataset(cfg)` calls it, `list_datasets()` names the loaders, `register_dataset(name)` adds one.
Paths in dataset configs are relative to the project root."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np

from pruners.registry import Registry

from .envs.miniworld import load_miniworld
from .episode import Episode
from .paths import ROOT

VLNCE_HELP = "download the VLN-CE episodes (github.com/jacobkrantz/VLN-CE, 'Data') into data_root"


def read_json(path: str | Path) -> dict:
    """A `.json` or `.json.gz` file; a missing file names the expected path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"expected VLN-CE data at {path}: {VLNCE_HELP}")
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path}: not VLN-CE data (invalid JSON at line {err.lineno}, column {err.colno}: {err.msg})"
        ) from None
    except (UnicodeDecodeError, OSError, EOFError) as err:  # not UTF-8; a truncated or non-gzip .gz
        raise ValueError(
            f"{path}: cannot be read as {'gzipped ' if path.suffix == '.gz' else ''}JSON ({err})"
        ) from None


def load_episodes(
    path: str | Path, gt_path: str | Path | None = None, languages: tuple[str, ...] | None = None
) -> list[Episode]:
    """Episodes of a VLN-CE split file (R2R or RxR schema), optionally joined with its `_gt` file
    and filtered to `languages` (RxR `instruction.language`)."""
    data = read_json(path)
    if "episodes" not in data:
        raise ValueError(f"{path} is not a VLN-CE episode file (no 'episodes' key)")
    gt = read_json(gt_path) if gt_path is not None else {}
    out = []
    for ep in data["episodes"]:
        ins = ep["instruction"]
        lang = ins.get("language")
        if languages is not None and lang is not None and lang not in languages:
            continue
        key = str(ep["episode_id"])
        g = gt.get(key)
        goal = ep["goals"][0]
        out.append(
            Episode(
                episode_id=key,
                trajectory_id=str(ep["trajectory_id"]),
                scene_id=ep["scene_id"],
                instruction=ins["instruction_text"],
                start_position=np.asarray(ep["start_position"], dtype=np.float64),
                start_rotation=np.asarray(ep["start_rotation"], dtype=np.float64),
                goal=np.asarray(goal["position"], dtype=np.float64),
                goal_radius=float(goal.get("radius", 3.0)),
                reference_path=np.asarray(ep["reference_path"], dtype=np.float64),
                language=lang,
                geodesic_distance=(ep.get("info") or {}).get("geodesic_distance"),
                gt_locations=None if g is None else np.asarray(g["locations"], dtype=np.float64),
                gt_actions=[] if g is None else list(g["actions"]),
            )
        )
    if gt_path is not None:
        missing = [e.episode_id for e in out if e.gt_locations is None]
        if missing:
            raise KeyError(f"{gt_path} has no ground truth for episodes {missing[:10]}")
    return out


def r2r_files(data_root: str | Path, split: str) -> tuple[Path, Path]:
    """R2R-CE split and `_gt` paths under `data_root`."""
    base = Path(data_root) / "R2R_VLNCE_v1-3_preprocessed" / split
    return base / f"{split}.json.gz", base / f"{split}_gt.json.gz"


def rxr_files(data_root: str | Path, split: str, role: str = "guide") -> tuple[Path, Path]:
    """RxR-CE split and `_gt` paths under `data_root` (`role`: guide or follower)."""
    if role not in ("guide", "follower"):
        raise ValueError(f"role must be 'guide' or 'follower', got {role!r}")
    base = Path(data_root) / "RxR_VLNCE_v0" / split
    return base / f"{split}_{role}.json.gz", base / f"{split}_{role}_gt.json.gz"


REGISTRY = Registry("dataset loader")
DATASETS = REGISTRY.entries
register_dataset = REGISTRY.register  # function decorator: `loader(cfg: dict) -> list[Episode]` under `name`
list_datasets = REGISTRY.names


def load_dataset(cfg) -> list[Episode]:
    """Episodes of a dataset config (a dict or DictConfig with `name` and optionally `loader`)."""
    cfg = dict(cfg)
    loader = cfg.get("loader") or cfg["name"]
    if loader not in DATASETS:
        raise KeyError(
            f"dataset {cfg['name']!r}: unknown loader {loader!r}; valid loaders: {', '.join(list_datasets())}"
        )
    return DATASETS[loader](cfg)


def _languages(cfg: dict) -> tuple[str, ...] | None:
    return tuple(cfg["languages"]) if cfg.get("languages") else None


@register_dataset("r2r")
def r2r(cfg: dict) -> list[Episode]:
    """R2R-CE `split` under `data_root`."""
    return load_episodes(*r2r_files(ROOT / cfg["data_root"], cfg["split"]))


@register_dataset("rxr")
def rxr(cfg: dict) -> list[Episode]:
    """RxR-CE `split` / `role` under `data_root`, filtered to `languages`."""
    path, gt = rxr_files(ROOT / cfg["data_root"], cfg["split"], cfg["role"])
    return load_episodes(path, gt, languages=_languages(cfg))


@register_dataset("vlnce_file")
def vlnce_file(cfg: dict) -> list[Episode]:
    """One VLN-CE episode file `path` (and its `gt_path`), filtered to `languages`."""
    gt = ROOT / cfg["gt_path"] if cfg.get("gt_path") else None
    return load_episodes(ROOT / cfg["path"], gt, _languages(cfg))


@register_dataset("miniworld")
def miniworld(cfg: dict) -> list[Episode]:
    """Generated MiniWorld episodes: `count` of `split` in `style` (goal, r2r or rxr)."""
    return load_miniworld(cfg["split"], int(cfg["count"]), cfg["style"])

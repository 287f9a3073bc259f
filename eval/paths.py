"""Where the project's files are: paths in configs are relative to the project root; run folders are named by
what changes their results (`run_group` / `run_name`, OmegaConf resolvers the configs use)."""

from __future__ import annotations

import re
from pathlib import Path

from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]


def _part(value) -> str:
    """A path-safe folder-name part."""
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", str(value)).strip("-") or "none"


def run_group(dataset: str, split, env: str, model: str, checkpoint, preset) -> str:
    """`<dataset>-<split>-<env>/<model>-<checkpoint folder name | preset-<name>>`: the experiment a run folder
    belongs to, so that runs of other data, simulators or agents never share (and resume) one folder."""
    agent = Path(str(checkpoint)).name if checkpoint else f"preset-{preset}"
    data = "-".join(_part(x) for x in (dataset, split, env) if x is not None)
    return f"{data}/{_part(model)}-{_part(agent)}"


def run_name(pruner: str, ratio, keep) -> str:
    """`<pruner>_r<ratio>`, or `<pruner>_k<keep>` with an explicit budget (which overrides the ratio)."""
    return f"{_part(pruner)}_k{keep}" if keep is not None else f"{_part(pruner)}_r{ratio}"


for _name, _fn in (("run_group", run_group), ("run_name", run_name)):
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)


def project_path(path: str | Path) -> Path:
    """`path` as given when it exists or is absolute, else relative to the project root (the shipped zoo
    agent or data, named from another working folder)."""
    path = Path(path)
    if not path.is_absolute() and not path.exists() and (ROOT / path).exists():
        return ROOT / path
    return path

"""Environments: `reset(episode) -> rgb`, `step(action) -> rgb`, `position`, `geodesic(p)` (optional)."""

from __future__ import annotations

from .habitat import HabitatVLN
from .kinematic import KinematicEnv
from .miniworld import MiniWorldVLN

ENVS = {"habitat": HabitatVLN, "kinematic": KinematicEnv, "miniworld": MiniWorldVLN}


def build_env(name: str, **cfg):
    if name not in ENVS:
        raise KeyError(f"unknown env {name!r}; valid names: {', '.join(sorted(ENVS))}")
    return ENVS[name](**cfg)

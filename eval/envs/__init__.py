"""Environments: `reset(episode) -> rgb`, `step(action) -> rgb`, `position`, `geodesic(p)` (see `base.VLNEnv`).

`build_env(name, **cfg)` makes one, `list_envs()` names them, `register_env(name)` adds one.
"""

from __future__ import annotations

from .base import ENVS, VLNEnv, build_env, list_envs, register_env
from .habitat import HabitatVLN
from .kinematic import KinematicEnv
from .miniworld import MiniWorldVLN

__all__ = ["ENVS", "HabitatVLN", "KinematicEnv", "MiniWorldVLN", "VLNEnv", "build_env", "list_envs", "register_env"]

"""What every environment shares: VLN-CE's action space, the step limit and the STOP bookkeeping."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from pruners.registry import Registry

from ..episode import Episode

FORWARD_M, TURN_DEG = 0.25, 15.0  # VLN-CE: MOVE_FORWARD 0.25 m, TURN_LEFT / TURN_RIGHT 15 degrees
ACTIONS, ACTION_NAMES = (0, 1, 2, 3), "0 (STOP), 1 (FORWARD), 2 (LEFT) or 3 (RIGHT)"


def yaw_of(quaternion: np.ndarray) -> float:
    """Yaw (radians, about +y) of a habitat `[x, y, z, w]` rotation about the vertical axis."""
    return 2.0 * math.atan2(float(quaternion[1]), float(quaternion[3]))


class VLNEnv:
    """`reset(episode) -> rgb`, `step(action) -> rgb` (0 STOP, 1 forward, 2 left, 3 right), `done`,
    `stop_called`, `position`; subclasses implement `_start`, `_move` and `observe`."""

    def __init__(self, max_steps: int = 500, image_size: int = 224, success_distance: float = 3.0):
        if max_steps < 1 or image_size < 8 or not success_distance > 0:
            raise ValueError(
                f"max_steps must be >= 1, image_size >= 8 and success_distance > 0, "
                f"got {max_steps}, {image_size}, {success_distance}"
            )
        self.max_steps, self.image_size, self.success_distance = max_steps, image_size, success_distance

    def reset(self, episode: Episode) -> np.ndarray:
        self._start(episode)
        self.steps, self.stop_called = 0, False
        return self.observe()

    @property
    def done(self) -> bool:
        return self.stop_called or self.steps >= self.max_steps

    def step(self, action: int, deferred: bool = False) -> np.ndarray | Callable[[], np.ndarray]:
        """Take `action`; returns the new frame or, with `deferred`, a zero-argument callable that returns it
        (an env that can render a past view, such as MiniWorld, then renders only the frames a model reads;
        the others render now)."""
        self._advance(action)
        return self.view() if deferred else self.observe()

    def view(self) -> Callable[[], np.ndarray]:
        """The current frame as a zero-argument callable; this env renders it now."""
        frame = self.observe()
        return lambda: frame

    def replay(self, episode: Episode, actions: list[int]) -> np.ndarray:
        """Start `episode` and take `actions` as `step` does, up to the first STOP or the step limit, without
        rendering; returns the final `position`. The env is left unobserved: `reset` next."""
        bad = [a for a in actions if a not in ACTIONS]
        if bad:
            raise ValueError(f"actions must be {ACTION_NAMES}, got {bad[0]!r}")
        self._start(episode)
        self.steps, self.stop_called = 0, False
        for action in actions:
            if self.done:
                break
            self._advance(action)
        return np.array(self.position, dtype=np.float64)

    def _advance(self, action: int) -> None:
        """One step's bookkeeping and move (no frame)."""
        if action not in ACTIONS:
            raise ValueError(f"action must be {ACTION_NAMES}, got {action!r}")
        if self.done:
            raise RuntimeError("episode is over; call reset()")
        self.steps += 1
        if action == 0:
            self.stop_called = True
        else:
            self._move(action)

    def _start(self, episode: Episode) -> None:
        raise NotImplementedError

    def _move(self, action: int) -> None:
        raise NotImplementedError

    def observe(self) -> np.ndarray:
        raise NotImplementedError


REGISTRY = Registry("env", base=VLNEnv)
ENVS = REGISTRY.entries
register_env = REGISTRY.register  # class decorator: a `VLNEnv` subclass under `name` (= conf/env/<name>.yaml)
list_envs = REGISTRY.names


def build_env(name: str, **cfg) -> VLNEnv:
    """An environment by registry name; an unknown name raises `KeyError` listing the valid ones."""
    return REGISTRY.get(name)(**cfg)

"""A blind VLN-CE stand-in: the agent moves on the episode's floor plane with VLN-CE's actions
(0.25 m forward, 15 degree turns, no collisions, no drift) and sees a synthetic frame that encodes
its heading and position. For plumbing, latency and CPU smoke runs on real VLN-CE episodes; its
success rates say nothing about navigation."""

from __future__ import annotations

import math

import numpy as np

from ..episode import Episode
from .base import FORWARD_M, TURN_DEG, VLNEnv, register_env, yaw_of


@register_env("kinematic")
class KinematicEnv(VLNEnv):
    def _start(self, episode: Episode) -> None:
        self.position = episode.start_position.astype(np.float64).copy()
        self.yaw = yaw_of(episode.start_rotation)

    def _move(self, action: int) -> None:
        if action == 1:  # habitat: the agent looks along -z of its frame
            self.position += FORWARD_M * np.array([-math.sin(self.yaw), 0.0, -math.cos(self.yaw)])
        else:
            self.yaw += math.radians(TURN_DEG if action == 2 else -TURN_DEG)

    def observe(self) -> np.ndarray:
        """A deterministic `(S, S, 3)` uint8 frame: hue bands from the heading, stripes from the position."""
        u, v = np.meshgrid(np.linspace(0.0, 1.0, self.image_size), np.linspace(0.0, 1.0, self.image_size))
        r = np.sin(self.yaw + 2 * math.pi * u)
        g = np.sin(4 * self.position[0] + 6 * v)
        b = np.sin(4 * self.position[2] + 6 * (u + v))
        return (127.5 * (1.0 + np.stack([r, g, b], axis=-1))).astype(np.uint8)

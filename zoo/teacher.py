"""The expert the zoo agent imitates: MiniWorld's shortest-path follower made imitable."""

from __future__ import annotations

import math

import numpy as np

from eval.envs.base import TURN_DEG
from eval.envs.miniworld import MiniWorldVLN, heading_to

from .oracle import goal_landmark


class Teacher:
    """The expert the agent imitates: the shortest-path follower with STOP within `stop` m (inside
    the success radius, so a learner that stops a step early still succeeds) and, with `search`,
    a visual search first: turn left until the goal landmark has been in view (its centre at least
    5 degrees inside the camera's field; the frames are square, so it spans `cam_fov_y`), since the
    shortest way round is invisible to a learner that has not seen the object yet.

    With `approach="object"` (and `search`) it then heads for the goal object itself while the
    object is in view: turn towards its centre when off by more than half a turn, else forward,
    so its actions follow from where the object's patches lie in the frame (the distance field's
    way to the goal point in front of the object agrees with that on ~37 % of such steps, this on
    ~81 %). It hands over to the field for good within `near` m of the goal, or when walking
    towards the object would hit something."""

    def __init__(self, env: MiniWorldVLN, search: bool, stop: float, approach: str = "field", near: float = 1.0):
        if approach not in ("field", "object"):
            raise ValueError(f"approach={approach!r}: expected 'field' or 'object'")
        self.env, self.stop, self.near = env, stop, near
        self.landmark = goal_landmark(env) if search else None
        self.seen = not search
        self.steer = approach == "object" and search  # heading for the object (until handed over)

    def visible(self, bearing: float | None = None) -> bool:
        """Whether the goal object's centre is in view (at `bearing`, default: the current one)."""
        bearing = self._bearing() if bearing is None else bearing
        return abs(bearing) < math.radians(self.env.world.agent.cam_fov_y / 2 - 5.0)

    def _bearing(self) -> float:
        """The goal object's centre relative to the heading, in (-pi, pi] (positive: to the left)."""
        agent = self.env.world.agent
        want = heading_to(agent.pos, np.array([self.landmark.x, 0.0, self.landmark.z]))
        return (want - agent.dir + math.pi) % (2 * math.pi) - math.pi

    def observe(self) -> None:
        """Update what has been seen from the agent's current pose (after every executed step)."""
        self.seen = self.seen or self.visible()

    def action(self) -> int:
        if not self.seen:
            return 2
        field = self.env.expert_action(self.stop)
        if not self.steer or field == 0:
            return field
        bearing = self._bearing()
        if not self.visible(bearing):
            return field
        if self.env.geodesic(self.env.position) <= self.near:
            self.steer = False
            return field
        if abs(bearing) > math.radians(TURN_DEG / 2):
            return 2 if bearing > 0 else 3
        if self.env.ahead() is None:
            self.steer = False
            return field
        return 1

    def chunk(self, n: int) -> list[int]:
        """The next `n` actions from the current state (simulated with the env's own collision rules,
        then the agent is put back); ends at STOP. A hand-over decided for the first action stands,
        as if `action` had been called."""
        agent = self.env.world.agent
        pos, heading, seen = agent.pos.copy(), agent.dir, self.seen
        out: list[int] = []
        steer = self.steer
        try:
            for _ in range(n):
                self.observe()
                out.append(self.action())
                if len(out) == 1:
                    steer = self.steer
                if out[-1] == 0:
                    break
                self.env._move(out[-1])
        finally:
            agent.pos, agent.dir, self.seen, self.steer = pos, heading, seen, steer
        return out

"""The MiniWorld VLN environment (VLN-CE actions: 0.25 m forward, 15 degree turns, no drift, walls block) and the
shortest-path expert's step."""

from __future__ import annotations

import math

import numpy as np

from ...episode import Episode
from ..base import FORWARD_M, TURN_DEG, VLNEnv, register_env, yaw_of
from .houses import AGENT_RADIUS, CELL, EXPERT_CLEARANCE, Grid, make_house
from .rendering import _world_class


def _yaw_to_quaternion(dir_rad: float) -> list[float]:
    """MiniWorld heading (looking along (cos d, 0, -sin d)) -> habitat [x, y, z, w] yaw quaternion
    (habitat looks along -z at yaw 0, so yaw = d - pi / 2)."""
    yaw = dir_rad - math.pi / 2
    return [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]


@register_env("miniworld")
class MiniWorldVLN(VLNEnv):
    """The environment (see `VLNEnv`), with `position` (x, 0, z) and `geodesic(p)` to the goal.
    `camera_height` (m) and `hfov` (degrees; the frames are square) set the agent's camera; the defaults
    are StreamVLN's Habitat camera (`habitat.PRESETS`, 1.25 m), under which a goal object stays in view
    up to its goal point (MiniWorld's own 1.5 m and 60 degrees lose small objects below the frame ~2 m
    before it)."""

    world = None
    seed = None
    started = 0  # episodes started: a deferred frame belongs to one

    def __init__(self, *args, signs: bool = True, camera_height: float = 1.25, hfov: float = 79.0, **kwargs):
        super().__init__(*args, **kwargs)
        if not 0 < camera_height < 2.74:
            raise ValueError(f"camera_height must be in (0, 2.74) m (under MiniWorld's ceiling), got {camera_height!r}")
        if not 0 < hfov < 180:
            raise ValueError(f"hfov must be in (0, 180) degrees, got {hfov!r}")
        self.signs, self.camera_height, self.hfov = signs, float(camera_height), float(hfov)

    def _build(self, seed: int) -> None:
        """Make house `seed` the scene. One MiniWorld world serves every house: each new world opens a
        GL context and frame buffers that MiniWorld never frees (~45 MB per house)."""
        self.house = make_house(seed)
        if self.world is None:
            # the human-view frame buffer is never used: keep it tiny
            self.world = _world_class()(self, obs_width=self.image_size, obs_height=self.image_size, domain_rand=False)
        self.world.reset(seed=seed)
        self.seed = seed
        self.grid, self.expert_grid = Grid(self.house, AGENT_RADIUS), Grid(self.house, AGENT_RADIUS + EXPERT_CLEARANCE)

    def _start(self, episode: Episode) -> None:
        seed = int(episode.scene_id.rsplit("_", 1)[-1])
        if seed != self.seed:
            self._build(seed)
        self.started += 1
        self.goal = np.asarray(episode.goal, dtype=np.float64)
        self.field = self.grid.distance_field(self.goal[0], self.goal[2])
        self.expert_field = self.expert_grid.distance_field(self.goal[0], self.goal[2])
        agent = self.world.agent
        agent.cam_height, agent.cam_fov_y = self.camera_height, self.hfov  # square frames: hfov = vertical fov
        agent.pos = np.array([episode.start_position[0], 0.0, episode.start_position[2]])
        agent.dir = yaw_of(episode.start_rotation) + math.pi / 2  # habitat yaw 0 looks along -z
        self._last = None

    @property
    def position(self) -> np.ndarray:
        return np.array(self.world.agent.pos, dtype=np.float64)

    def geodesic(self, p: np.ndarray) -> float:
        """Shortest-path distance to the goal (euclidean where p lies off the grid's free cells)."""
        d = self.field[self.grid.cell(float(p[0]), float(p[2]))]
        return float(d) if np.isfinite(d) else float(np.linalg.norm((np.asarray(p) - self.goal)[[0, 2]]))

    def ahead(self) -> np.ndarray | None:
        """Where MOVE_FORWARD would take the agent, or None when something is in the way."""
        agent = self.world.agent
        new = agent.pos + FORWARD_M * agent.dir_vec
        return None if self.world.intersect(agent, new, agent.radius) else new

    def _move(self, action: int) -> None:
        agent = self.world.agent
        if action == 1:
            new = self.ahead()
            if new is not None:
                agent.pos = new
        else:
            agent.dir += math.radians(TURN_DEG if action == 2 else -TURN_DEG)

    def observe(self) -> np.ndarray:
        return self.world.render_obs()

    def view(self):
        """The current frame as a zero-argument callable that renders it from this pose when called, as long
        as the episode lasts (the world is static, so the pixels are those `observe` gives now)."""
        pos, direction, started = np.array(self.world.agent.pos), float(self.world.agent.dir), self.started

        def render() -> np.ndarray:
            if self.started != started:
                raise RuntimeError("a deferred MiniWorld frame is rendered after its episode ended")
            agent = self.world.agent
            now = agent.pos, agent.dir
            agent.pos, agent.dir = pos, direction
            try:
                return self.observe()
            finally:
                agent.pos, agent.dir = now

        return render

    def expert_action(self, stop: float = 1.0) -> int:
        """The shortest-path follower's next action, STOP within `stop` m (see `expert_step`)."""
        return expert_step(
            self.position,
            self.world.agent.dir,
            self.expert_grid,
            self.expert_field,
            self.geodesic(self.position),
            stop=stop,
        )


def expert_step(
    pos: np.ndarray,
    heading: float,
    grid: Grid,
    field: np.ndarray,
    geodesic: float,
    lookahead: int = 6,
    stop: float = 1.0,
) -> int:
    """Follow the distance field: from the agent's cell (or the nearest cell with the expert's
    clearance) walk `lookahead` cells down its steepest-descent chain and head for that cell
    (turning when off by more than 7.5 degrees); stop within `stop` m of the goal."""
    if geodesic < stop:
        return 0
    i, j = grid.cell(pos[0], pos[2])
    if not grid.free[i, j]:  # outside the expert's clearance: head back to the nearest cell inside it
        i, j = grid.cell(*grid.nearest_free(pos[0], pos[2]))
    nx, nz = field.shape
    for _ in range(lookahead):
        best = (field[i, j], i, j)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if 0 <= a < nx and 0 <= b < nz and field[a, b] < best[0]:
                    best = (field[a, b], a, b)
        if (best[1], best[2]) == (i, j):
            break
        i, j = best[1], best[2]
    tx, tz = grid.x0 + CELL * i, grid.z0 + CELL * j
    want = math.atan2(-(tz - pos[2]), tx - pos[0])  # MiniWorld: dir_vec = (cos d, 0, -sin d)
    diff = (want - heading + math.pi) % (2 * math.pi) - math.pi
    if abs(diff) > math.radians(TURN_DEG / 2):
        return 2 if diff > 0 else 3
    return 1

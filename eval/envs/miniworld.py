"""Embedded VLN benchmark in MiniWorld (CPU, headless EGL): procedural houses of 3-6 rooms on a 2 x 3
plan joined by 1.5 m doorways, textured walls and floors, 6-12 landmarks (coloured boxes, balls and
keys and mesh objects: office chair, desk, barrel, rubber duck, potted tree, traffic cone, first-aid
kit), room-name signs, VLN-CE actions (0.25 m forward, 15 degree turns, no drift, walls block),
geodesic distance from an occupancy grid (Dijkstra), an expert that follows it, and episodes in the
VLN-CE schema with R2R- or RxR-style instructions generated from the expert path."""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass

import numpy as np

from ..episode import Episode
from .base import FORWARD_M, TURN_DEG, VLNEnv, register_env, yaw_of

CELL = 0.1
AGENT_RADIUS, EXPERT_CLEARANCE = 0.4, 0.15  # the expert keeps this much more room than it needs
ROOM_NAMES = ["kitchen", "bedroom", "living room", "hallway", "office", "bathroom", "dining room", "study"]
WALLS = {"brick_wall": "brick", "drywall": "white", "stucco": "stucco", "wood_planks": "wooden",
         "concrete": "concrete", "cinder_blocks": "cinder-block", "marble": "marble"}  # fmt: skip
FLOORS = {"wood": "wooden", "floor_tiles_bw": "checkered", "asphalt": "dark", "concrete_tiles": "tiled",
          "cardboard": "brown", "marble": "marble"}  # fmt: skip
COLORS = ["red", "green", "blue", "purple", "yellow", "grey"]
# kind -> (miniworld size or height, footprint radius in m (measured from the entities), words)
LANDMARKS = {
    "box": (0.8, 0.57, "box"),
    "ball": (0.6, 0.43, "ball"),
    "key": (0.35, 0.43, "key"),
    "office_chair": (1.0, 0.43, "office chair"),
    "office_desk": (0.9, 0.53, "desk"),
    "barrel": (1.0, 0.49, "barrel"),
    "duckie": (0.6, 0.41, "rubber duck"),
    "tree": (1.2, 0.79, "potted tree"),
    "cone": (0.6, 0.27, "traffic cone"),
    "medkit": (0.4, 0.26, "first-aid kit"),
}
COLOURED = ("box", "ball", "key")
SIZES = np.arange(4.0, 6.5, 0.5)
GAP, DOOR = 0.2, 1.5
PLAN = (2, 3)  # rows (z) x columns (x) of room slots


@functools.cache
def _world_class():
    """The MiniWorld env class that lays out its owner's current `house` on every reset."""
    mw, entity = _miniworld()

    class World(mw.MiniWorldEnv):
        def __init__(self, owner: "MiniWorldVLN", **kwargs):
            self.owner = owner
            super().__init__(window_width=8, window_height=8, **kwargs)

        def _gen_world(self):
            house = self.owner.house
            rooms = [
                self.add_rect_room(x0, x1, z0, z1, wall_tex=wall, floor_tex=floor)
                for (x0, x1, z0, z1), wall, floor in zip(house.rooms, house.walls, house.floors)
            ]
            for a, b, axis, c in house.doors:
                span = {"min_z": c - DOOR / 2, "max_z": c + DOOR / 2} if axis == "x" else {}
                span = span or {"min_x": c - DOOR / 2, "max_x": c + DOOR / 2}
                self.connect_rooms(rooms[a], rooms[b], **span)
            for lm in house.landmarks:
                size = LANDMARKS[lm.kind][0]
                if lm.kind in COLOURED:
                    ent = {"box": entity.Box, "ball": entity.Ball, "key": entity.Key}[lm.kind](color=lm.color)
                else:
                    # not static: MiniWorld bakes static entities into a display list at reset, so a frame
                    # rendered without the object (zoo_sanity.GoalRemoved) would still show it
                    ent = entity.MeshEnt(mesh_name=lm.kind, height=size, static=False)
                self.place_entity(ent, pos=np.array([lm.x, 0.0, lm.z]), dir=lm.dir)
            if self.owner.signs:
                for pos, facing, text in room_signs(house):
                    self.entities.append(entity.TextFrame(pos=pos, dir=facing, str=text, height=0.25))
            self.place_agent(pos=np.array([house.rooms[0][0] + 1.0, 0.0, house.rooms[0][2] + 1.0]), dir=0.0)

    return World


def _miniworld():
    os.environ.setdefault("PYGLET_HEADLESS", "true")
    try:
        import pyglet

        pyglet.options["headless"] = True
        if "PYGLET_DEBUG_GL" not in os.environ:  # no glGetError after every GL call: same frames, rollouts ~8 % faster
            pyglet.options["debug_gl"] = False
        import miniworld.entity as entity
        import miniworld.miniworld as mw
        import miniworld.opengl as opengl
    except ImportError as err:
        raise ImportError(
            "env=miniworld needs miniworld==2.1.0 and pyglet==1.5.31 (pip install -e .) and the EGL libraries "
            "(apt-get install libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglu1-mesa libopengl0 libgbm1)"
        ) from err
    opengl.Texture.load = classmethod(_load_texture)  # rooms, entities and meshes all load through it
    return mw, entity


def texture_rows(path: str) -> np.ndarray:
    """An image file's RGBA pixels `(H, W, 4)` uint8 with the rows bottom up (GL's order)."""
    from PIL import Image

    with Image.open(path) as img:
        return np.ascontiguousarray(np.asarray(img.convert("RGBA"))[::-1])


def _load_texture(cls, path: str):
    """MiniWorld's `Texture.load` with Pillow decoding the PNG: the same GL texture (the image's RGB
    channels, mipmaps, trilinear filtering; frames identical) without pyglet's pure-Python pixel
    conversion, which took ~0.3-1 s a texture, once per process."""
    import pyglet
    from pyglet import gl

    rgba = texture_rows(path)
    height, width = rgba.shape[:2]
    tex = pyglet.image.Texture.create(width, height)
    gl.glEnable(tex.target)
    gl.glBindTexture(tex.target, tex.id)
    gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGB, width, height, 0, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, rgba.tobytes())
    gl.glHint(gl.GL_GENERATE_MIPMAP_HINT, gl.GL_NICEST)
    gl.glGenerateMipmap(gl.GL_TEXTURE_2D)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR_MIPMAP_LINEAR)
    gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
    return tex


@dataclass(frozen=True)
class Landmark:
    kind: str
    color: str | None
    x: float
    z: float
    room: int
    dir: float

    @property
    def radius(self) -> float:
        return LANDMARKS[self.kind][1]

    @property
    def words(self) -> str:
        noun = LANDMARKS[self.kind][2]
        return f"{self.color} {noun}" if self.color else noun


@dataclass
class House:
    """rooms: (min_x, max_x, min_z, max_z); doors: (room a, room b, axis, centre) with `axis` "x" when
    b is east of a (the door spans z = centre +- DOOR / 2 on a's east wall) and "z" when b is south of a
    (x = centre +- DOOR / 2); walls / floors: MiniWorld texture names per room."""

    rooms: list[tuple[float, float, float, float]]
    names: list[str]
    doors: list[tuple[int, int, str, float]]
    landmarks: list[Landmark]
    walls: list[str]
    floors: list[str]

    def room_at(self, x: float, z: float) -> int | None:
        for i, (x0, x1, z0, z1) in enumerate(self.rooms):
            if x0 <= x <= x1 and z0 <= z <= z1:
                return i
        return None


def _plan(rng: np.random.Generator, n: int) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """`n` connected slots of the plan grown from a random one, and the tree edges (parent, child)."""
    rows, cols = PLAN
    cells = [(int(rng.integers(rows)), int(rng.integers(cols)))]
    edges = []
    while len(cells) < n:
        frontier = sorted(
            {(r + dr, c + dc) for r, c in cells for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0))
             if 0 <= r + dr < rows and 0 <= c + dc < cols} - set(cells)
        )  # fmt: skip
        nxt = frontier[int(rng.integers(len(frontier)))]
        near = [i for i, (r, c) in enumerate(cells) if abs(r - nxt[0]) + abs(c - nxt[1]) == 1]
        edges.append((near[int(rng.integers(len(near)))], len(cells)))
        cells.append(nxt)
    return cells, edges


def _place_landmarks(rng, rooms, doors, n_rooms) -> list[Landmark]:
    """Two landmarks per room against its walls, clear of the doorways and of each other, all distinct."""
    pool = [(k, str(c)) for k in COLOURED for c in rng.permutation(COLORS)[:3]]
    pool += [(k, None) for k in LANDMARKS if k not in COLOURED]
    picks = [pool[i] for i in rng.permutation(len(pool))]
    door_points = []
    for a, b, axis, c in doors:
        wall = rooms[a][1] if axis == "x" else rooms[a][3]
        door_points.append((wall, c) if axis == "x" else (c, wall))
    out: list[Landmark] = []
    for room in range(n_rooms):
        x0, x1, z0, z1 = rooms[room]
        placed = 0
        for pick in list(picks):
            kind, color = pick
            r = LANDMARKS[kind][1]
            for _ in range(30):
                side = int(rng.integers(4))
                t = float(rng.uniform(0.2, 0.8))
                x = x0 + r + 0.15 if side == 0 else x1 - r - 0.15 if side == 1 else x0 + t * (x1 - x0)
                z = z0 + r + 0.15 if side == 2 else z1 - r - 0.15 if side == 3 else z0 + t * (z1 - z0)
                if all(math.hypot(x - dx, z - dz) > r + 1.6 for dx, dz in door_points) and all(
                    math.hypot(x - o.x, z - o.z) > r + o.radius + 1.3 for o in out
                ):
                    out.append(
                        Landmark(kind, color, round(x, 3), round(z, 3), room, float(rng.uniform(0, 2 * math.pi)))
                    )
                    picks.remove(pick)
                    placed += 1
                    break
            if placed == 2:
                break
    return out


def make_house(seed: int) -> House:
    """A deterministic house: 3-6 rooms of 4-6 m on a 2 x 3 plan, a spanning tree of doorways, distinct
    wall and floor textures, two landmarks per room; every room reachable with the expert's clearance."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 7))
    widths, depths = rng.choice(SIZES, PLAN[1]), rng.choice(SIZES, PLAN[0])
    xs = np.concatenate([[0.0], np.cumsum(widths + GAP)])
    zs = np.concatenate([[0.0], np.cumsum(depths + GAP)])
    cells, edges = _plan(rng, n)
    rooms = [(float(xs[c]), float(xs[c] + widths[c]), float(zs[r]), float(zs[r] + depths[r])) for r, c in cells]
    doors = []
    for i, j in edges:
        (ri, ci), (rj, cj) = cells[i], cells[j]
        a, b = (i, j) if (ri, ci) < (rj, cj) else (j, i)
        x0, x1, z0, z1 = rooms[a]
        if ri == rj:
            doors.append((a, b, "x", round(float(rng.uniform(z0 + 1.0, z1 - 1.0)), 2)))
        else:
            doors.append((a, b, "z", round(float(rng.uniform(x0 + 1.0, x1 - 1.0)), 2)))
    names = [str(s) for s in rng.permutation(ROOM_NAMES)[:n]]
    walls = [str(s) for s in rng.permutation(list(WALLS))[:n]]
    floors = [str(s) for s in rng.permutation(list(FLOORS))[:n]]
    for _ in range(20):
        house = House(rooms, names, doors, _place_landmarks(rng, rooms, doors, n), walls, floors)
        if Grid(house, AGENT_RADIUS + EXPERT_CLEARANCE).connected():
            return house
    raise RuntimeError(f"house seed {seed}: no landmark placement keeps every room reachable")


class Grid:
    """Occupancy grid of a house (cells of 0.1 m, free where the agent's centre may go) and the
    geodesic distance field to a goal (8-connected Dijkstra)."""

    def __init__(self, house: House, agent_radius: float = 0.4):
        xs = [r[0] for r in house.rooms] + [r[1] for r in house.rooms]
        zs = [r[2] for r in house.rooms] + [r[3] for r in house.rooms]
        self.x0, self.z0 = min(xs), min(zs)
        nx, nz = int(math.ceil((max(xs) - self.x0) / CELL)) + 1, int(math.ceil((max(zs) - self.z0) / CELL)) + 1
        cx = self.x0 + CELL * np.arange(nx)[:, None]
        cz = self.z0 + CELL * np.arange(nz)[None, :]
        free = np.zeros((nx, nz), dtype=bool)
        m = agent_radius
        for x0, x1, z0, z1 in house.rooms:
            free |= (cx >= x0 + m) & (cx <= x1 - m) & (cz >= z0 + m) & (cz <= z1 - m)
        for a, b, axis, c in house.doors:
            if axis == "x":
                free |= (
                    (cx >= house.rooms[a][1] - m - CELL)
                    & (cx <= house.rooms[b][0] + m + CELL)
                    & (np.abs(cz - c) <= DOOR / 2 - m)
                )
            else:
                free |= (
                    (cz >= house.rooms[a][3] - m - CELL)
                    & (cz <= house.rooms[b][2] + m + CELL)
                    & (np.abs(cx - c) <= DOOR / 2 - m)
                )
        for lm in house.landmarks:
            free &= (cx - lm.x) ** 2 + (cz - lm.z) ** 2 > (lm.radius + m) ** 2
        from scipy.ndimage import label

        labels, count = label(free, structure=np.ones((3, 3), dtype=bool))
        sizes = np.bincount(labels.ravel(), minlength=count + 1)
        sizes[0] = 0
        self.house, self.free = house, free
        self.reachable = labels == int(np.argmax(sizes))  # the largest 8-connected free region

    def connected(self) -> bool:
        """Whether the largest free region reaches into every room."""
        i, j = np.nonzero(self.reachable)
        x, z = self.x0 + CELL * i, self.z0 + CELL * j
        return all(np.any((x > x0) & (x < x1) & (z > z0) & (z < z1)) for x0, x1, z0, z1 in self.house.rooms)

    def nearest_free(self, x: float, z: float) -> tuple[float, float]:
        """The centre of the reachable free cell nearest to (x, z)."""
        i, j = np.nonzero(self.reachable)
        k = int(np.argmin((self.x0 + CELL * i - x) ** 2 + (self.z0 + CELL * j - z) ** 2))
        return self.x0 + CELL * i[k], self.z0 + CELL * j[k]

    def cell(self, x: float, z: float) -> tuple[int, int]:
        i = int(round((x - self.x0) / CELL))
        j = int(round((z - self.z0) / CELL))
        return min(max(i, 0), self.free.shape[0] - 1), min(max(j, 0), self.free.shape[1] - 1)

    def distance_field(self, goal_x: float, goal_z: float) -> np.ndarray:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        nx, nz = self.free.shape
        idx = np.arange(nx * nz).reshape(nx, nz)
        rows, cols, w = [], [], []
        for di, dj in [(1, 0), (0, 1), (1, 1), (1, -1)]:
            i1 = nx - di
            j0, j1 = (0, nz - dj) if dj >= 0 else (-dj, nz)
            ok = self.free[:i1, j0:j1] & self.free[di : i1 + di, j0 + dj : j1 + dj]
            rows.append(idx[:i1, j0:j1][ok])
            cols.append(idx[di : i1 + di, j0 + dj : j1 + dj][ok])
            w.append(np.full(int(ok.sum()), CELL * math.hypot(di, dj)))
        rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        graph = coo_matrix(
            (np.concatenate([w, w]), (np.concatenate([rows, cols]), np.concatenate([cols, rows]))),
            shape=(nx * nz, nx * nz),
        ).tocsr()
        gi, gj = self.cell(goal_x, goal_z)
        return dijkstra(graph, indices=int(idx[gi, gj])).reshape(nx, nz)


def room_signs(house: House) -> list[tuple[list[float], float, str]]:
    """A name sign per room, 1.9 m up on the first wall (north, south, west, east) whose middle metre
    is clear of doorways: (position on the wall, facing into the room, upper-case text)."""
    out = []
    for i, (x0, x1, z0, z1) in enumerate(house.rooms):
        mx, mz = (x0 + x1) / 2, (z0 + z1) / 2
        walls = [([mx, 1.9, z0], -math.pi / 2, "z", z0, mx), ([mx, 1.9, z1], math.pi / 2, "z", z1, mx),
                 ([x0, 1.9, mz], 0.0, "x", x0, mz), ([x1, 1.9, mz], math.pi, "x", x1, mz)]  # fmt: skip
        for pos, facing, axis, wall, mid in walls:
            blocked = False
            for a, b, door_axis, c in house.doors:
                if door_axis != axis or i not in (a, b):
                    continue
                on = house.rooms[a][1 if axis == "x" else 3], house.rooms[b][0 if axis == "x" else 2]
                blocked |= min(abs(wall - on[0]), abs(wall - on[1])) < 1e-6 and abs(c - mid) < DOOR / 2 + 0.5
            if not blocked:
                out.append((pos, facing, house.names[i].upper()))
                break
    return out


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


# geodesic range (m), most reference waypoints; "goal": the zoo's single-room object-goal curriculum
STYLES = {"r2r": (6.0, 12.0, 7), "rxr": (12.0, 30.0, 20), "goal": (3.0, 6.0, 5)}
GOAL_PHRASES = ["Go to the {} and stop.", "Walk to the {} and stop there.", "Find the {} and stop next to it."]


def heading_to(a: np.ndarray, b: np.ndarray) -> float:
    """MiniWorld heading from a to b (dir_vec = (cos d, 0, -sin d); larger d is further left)."""
    return math.atan2(-(b[2] - a[2]), b[0] - a[0])


def _turn(delta: float) -> str | None:
    """ "left" / "right" / "around", or None for (nearly) straight on."""
    d = (delta + math.pi) % (2 * math.pi) - math.pi
    if abs(d) < math.radians(35):
        return None
    if abs(d) > math.radians(135):
        return "around"
    return "left" if d > 0 else "right"


def _side(p: np.ndarray, q: np.ndarray, lm: Landmark) -> str:
    """Which side of the walking direction p -> q the landmark is on."""
    u = (q[0] - p[0], -(q[2] - p[2]))
    v = (lm.x - p[0], -(lm.z - p[2]))
    return "left" if u[0] * v[1] - u[1] * v[0] > 0 else "right"


def _segments(house: House, locations: np.ndarray) -> list[tuple[int, int, int]]:
    """The rooms the path visits in order: (room, first index, last index) of its locations."""
    out: list[list[int]] = []
    for i, p in enumerate(locations):
        room = house.room_at(float(p[0]), float(p[2]))
        if room is None:
            continue
        if out and out[-1][0] == room:
            out[-1][2] = i
        else:
            out.append([room, i, i])
    return [tuple(x) for x in out]


def describe_path(
    house: House, locations: np.ndarray, heading: float, goal: Landmark, style: str, rng: np.random.Generator
) -> str:
    """An instruction for the path `locations` (T, 3) walked from `heading` to `goal`: R2R-like (rooms,
    turns, one passed landmark per room, the goal; ~25-35 words) or RxR-like (also textures, distances,
    every passed landmark and its side, the goal's surroundings; ~70-130 words)."""
    segs = _segments(house, locations)
    sentences = []
    for n, (room, a, b) in enumerate(segs):
        first, last = n == 0, n == len(segs) - 1
        pts = locations[a : b + 1]
        h_in = heading if first else heading_to(pts[0], pts[min(4, len(pts) - 1)])
        target = np.array([goal.x, 0.0, goal.z]) if last else pts[-1]
        h_out = heading_to(pts[max(len(pts) - 5, 0)] if not last else pts[0], target)
        turn = _turn(h_out - h_in)
        passed = []
        for lm in house.landmarks:
            if lm.room != room or lm == goal:
                continue
            d = np.hypot(pts[:, 0] - lm.x, pts[:, 2] - lm.z)
            c = int(np.argmin(d))
            if d[c] < 2.0 and len(pts) > 1:
                passed.append((lm, _side(pts[max(c - 1, 0)], pts[min(c + 1, len(pts) - 1)], lm)))
        name = house.names[room]
        metres = max(1, round(float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))))
        if style == "r2r":
            past = f" past the {passed[0][0].words}" if passed else ""
            if first:
                verb = ["walk out of", "exit", "leave"][int(rng.integers(3))]
                head = f"Turn {turn} and {verb}" if turn else verb.capitalize()
                sentences.append(f"{head} the {name}{past}.")
            elif last:
                turned = f", turn {turn}" if turn else ""
                sentences.append(f"Enter the {name}{turned} and stop next to the {goal.words}.")
            else:
                then = f" and turn {turn}" if turn else " and continue straight"
                sentences.append(f"Go through the doorway into the {name}{past}{then}.")
            continue
        wall, floor = WALLS[house.walls[room]], FLOORS[house.floors[room]]
        passing = "".join(f", passing the {lm.words} on your {side}" for lm, side in passed)
        if first:
            sentences.append(f"You are standing in the {name}, the room with {wall} walls and a {floor} floor.")
            move = {None: "Walk straight ahead", "around": "Turn around and walk"}.get(turn, f"Turn {turn} and walk")
            sentences.append(f"{move} about {metres} metres to the doorway{passing}.")
        elif last:
            sentences.append(f"Go through the doorway into the {name}, which has a {floor} floor.")
            move = {None: "Look straight ahead", "around": "Turn around"}.get(turn, f"Turn {turn}")
            others = [lm for lm in house.landmarks if lm.room == room and lm != goal]
            near = f", not far from the {others[0].words}" if others else ""
            sentences.append(f"{move}: you will see the {goal.words}{near}.")
            sentences.append(f"Walk up to the {goal.words} and stop right next to it. That is your goal.")
        else:
            sentences.append(f"Go through the doorway into the {name}, the room with {wall} walls.")
            move = {None: "Keep going straight", "around": "Turn around and walk"}.get(turn, f"Turn {turn} and walk")
            sentences.append(f"{move} about {metres} metres to the next doorway{passing}.")
    return " ".join(sentences)


def goal_point(grid: Grid, house: House, lm: Landmark) -> np.ndarray:
    """A reachable point about a metre in front of the landmark, towards its room's middle."""
    x0, x1, z0, z1 = house.rooms[lm.room]
    d = np.array([(x0 + x1) / 2 - lm.x, (z0 + z1) / 2 - lm.z])
    d /= max(float(np.linalg.norm(d)), 1e-9)
    gx, gz = grid.nearest_free(lm.x + d[0] * (lm.radius + 0.9), lm.z + d[1] * (lm.radius + 0.9))
    return np.array([gx, 0.0, gz])


def _expert_rollout(grid: Grid, field: np.ndarray, start: np.ndarray, heading: float):
    """The expert's dense locations and actions from `start` (stepping as the env does, no walls hit)."""
    walls = Grid(grid.house, AGENT_RADIUS - 0.1)  # lenient cells: where the env lets the agent stand
    locations, actions, pos, h = [start.copy()], [], start.copy(), heading
    for _ in range(500):
        a = expert_step(pos, h, grid, field, float(field[grid.cell(pos[0], pos[2])]))
        actions.append(a)
        if a == 0:
            break
        if a == 1:
            new = pos + FORWARD_M * np.array([math.cos(h), 0.0, -math.sin(h)])
            if walls.free[walls.cell(new[0], new[2])]:
                pos = new
                locations.append(pos.copy())
        else:
            h += math.radians(TURN_DEG if a == 2 else -TURN_DEG)
    return np.stack(locations), actions


def _waypoints(locations: np.ndarray, most: int, spacing: float = 2.0) -> np.ndarray:
    """Sparse reference path: points at equal arc length along the dense path, about `spacing` apart,
    5 to `most` of them, first and last included."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(locations, axis=0), axis=1))])
    n = int(np.clip(round(arc[-1] / spacing) + 1, 5, most))
    idx = np.searchsorted(arc, np.linspace(0.0, arc[-1], n), side="left").clip(0, len(locations) - 1)
    return locations[idx]


def generate_episodes(split: str, count: int, style: str = "r2r", per_house: int = 3) -> list[dict]:
    """`count` episodes in the VLN-CE schema (plus `_gt` entries under "gt"), deterministic per split:
    houses of `train` seeds 0.., `val_seen` the same houses with other starts and goals, `val_unseen`
    seeds from 1_000_000. Start in one room, goal next to a landmark of another at a geodesic distance
    of 6-12 m (`style` "r2r", 5-7 reference waypoints) or 12-30 m ("rxr"; the longest path the house
    allows when it is smaller), instruction from `describe_path`; `style` "goal": start and landmark
    in the same room, 3-6 m apart (score it with a success distance of 1 m), "Go to the <landmark> and stop."."""
    if split not in ("train", "val_seen", "val_unseen"):
        raise ValueError(f"split must be train, val_seen or val_unseen, got {split!r}")
    if style not in STYLES:
        raise ValueError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
    if count < 0 or per_house < 1:
        raise ValueError(f"count must be >= 0 and per_house >= 1, got {count}, {per_house}")
    lo, hi, most = STYLES[style]
    base = 1_000_000 if split == "val_unseen" else 0
    episodes, fields = [], {}
    for k in range(count):
        house_seed = base + k // per_house
        style_id = list(STYLES).index(style)
        rng = np.random.default_rng([house_seed, k % per_house, 1 if split == "val_seen" else 0, style_id])
        if house_seed not in fields:
            house = make_house(house_seed)
            grid = Grid(house, AGENT_RADIUS + EXPERT_CLEARANCE)
            goals = [goal_point(grid, house, lm) for lm in house.landmarks]
            fields = {house_seed: (house, grid, goals, [grid.distance_field(g[0], g[2]) for g in goals])}
        house, grid, goals, goal_fields = fields[house_seed]
        best = None
        for _ in range(100):
            g = int(rng.integers(len(house.landmarks)))
            goal_room = house.landmarks[g].room
            rooms = [goal_room] if style == "goal" else [r for r in range(len(house.rooms)) if r != goal_room]
            x0, x1, z0, z1 = house.rooms[int(rng.choice(rooms))]
            sx, sz = grid.nearest_free(float(rng.uniform(x0 + 0.8, x1 - 0.8)), float(rng.uniform(z0 + 0.8, z1 - 0.8)))
            d = float(goal_fields[g][grid.cell(sx, sz)])
            if not np.isfinite(d) or (house.room_at(sx, sz) == goal_room) != (style == "goal"):
                continue
            miss = max(lo - d, d - hi, 0.0)
            if best is None or miss < best[0]:
                best = (miss, g, np.array([sx, 0.0, sz]), d)
            if miss == 0.0:
                break
        _, g, start, distance = best
        heading = float(rng.uniform(-math.pi, math.pi))
        locations, actions = _expert_rollout(grid, goal_fields[g], start, heading)
        if style == "goal":
            instruction = GOAL_PHRASES[int(rng.integers(len(GOAL_PHRASES)))].format(house.landmarks[g].words)
        else:
            instruction = describe_path(house, locations, heading, house.landmarks[g], style, rng)
        eid = f"{split}_{style}_{k}"
        episodes.append(
            {
                "episode_id": eid,
                "trajectory_id": eid,
                "scene_id": f"miniworld/house_{house_seed}",
                "start_position": start.tolist(),
                "start_rotation": _yaw_to_quaternion(heading),
                "info": {"geodesic_distance": distance},
                "goals": [{"position": goals[g].tolist(), "radius": 3.0}],
                "reference_path": _waypoints(locations, most).tolist(),
                "instruction": {"instruction_text": instruction},
                "gt": {"locations": locations.tolist(), "actions": actions, "forward_steps": len(locations) - 1},
            }
        )
    return episodes


def load_miniworld(split: str = "val_unseen", count: int = 30, style: str = "r2r") -> list[Episode]:
    """Generated episodes as `Episode`s (with their `_gt` locations)."""
    out = []
    for ep in generate_episodes(split, count, style):
        out.append(
            Episode(
                episode_id=ep["episode_id"],
                trajectory_id=ep["trajectory_id"],
                scene_id=ep["scene_id"],
                instruction=ep["instruction"]["instruction_text"],
                start_position=np.asarray(ep["start_position"]),
                start_rotation=np.asarray(ep["start_rotation"]),
                goal=np.asarray(ep["goals"][0]["position"]),
                reference_path=np.asarray(ep["reference_path"]),
                geodesic_distance=ep["info"]["geodesic_distance"],
                gt_locations=np.asarray(ep["gt"]["locations"]),
                gt_actions=ep["gt"]["actions"],
            )
        )
    return out

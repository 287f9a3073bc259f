"""MiniWorld houses: procedural layouts of 3-6 rooms on a 2 x 3 plan joined by 1.5 m doorways, textured walls
and floors, 6-12 landmarks, room-name signs, and the occupancy grid with its geodesic distances (Dijkstra)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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

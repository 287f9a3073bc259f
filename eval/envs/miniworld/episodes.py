"""Episodes in the VLN-CE schema, generated from expert paths through the houses, with R2R-, RxR- or goal-style
instructions."""

from __future__ import annotations

import math

import numpy as np

from ...episode import Episode
from ..base import FORWARD_M, TURN_DEG
from .env import _yaw_to_quaternion, expert_step
from .houses import AGENT_RADIUS, EXPERT_CLEARANCE, FLOORS, WALLS, Grid, House, Landmark, make_house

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

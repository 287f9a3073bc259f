"""Embedded VLN benchmark in MiniWorld (CPU, headless EGL): procedural houses of 3-6 rooms on a 2 x 3 plan joined
by 1.5 m doorways, textured walls and floors, 6-12 landmarks (coloured boxes, balls and keys and mesh objects:
office chair, desk, barrel, rubber duck, potted tree, traffic cone, first-aid kit), room-name signs, VLN-CE
actions, geodesic distance from an occupancy grid, an expert that follows it, and episodes in the VLN-CE schema
with R2R- or RxR-style instructions generated from the expert path.

`houses` (layouts, landmarks, the occupancy grid), `rendering` (MiniWorld through EGL), `env` (`MiniWorldVLN`,
the expert's step), `episodes` (generation and instructions)."""

from __future__ import annotations

from .env import MiniWorldVLN, expert_step
from .episodes import (
    GOAL_PHRASES,
    STYLES,
    describe_path,
    generate_episodes,
    goal_point,
    heading_to,
    load_miniworld,
)
from .houses import (
    AGENT_RADIUS,
    CELL,
    COLORS,
    DOOR,
    EXPERT_CLEARANCE,
    FLOORS,
    LANDMARKS,
    ROOM_NAMES,
    WALLS,
    Grid,
    House,
    Landmark,
    make_house,
    room_signs,
)
from .rendering import texture_rows

__all__ = [
    "AGENT_RADIUS",
    "CELL",
    "COLORS",
    "DOOR",
    "EXPERT_CLEARANCE",
    "FLOORS",
    "GOAL_PHRASES",
    "LANDMARKS",
    "ROOM_NAMES",
    "STYLES",
    "WALLS",
    "Grid",
    "House",
    "Landmark",
    "MiniWorldVLN",
    "describe_path",
    "expert_step",
    "generate_episodes",
    "goal_point",
    "heading_to",
    "load_miniworld",
    "make_house",
    "room_signs",
    "texture_rows",
]

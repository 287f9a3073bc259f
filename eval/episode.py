"""The episode record every dataset reader produces and every environment runs."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Episode:
    """One VLN-CE episode (positions in metres, habitat frame, y up)."""

    episode_id: str
    trajectory_id: str
    scene_id: str
    instruction: str
    start_position: np.ndarray  # (3,)
    start_rotation: np.ndarray  # (4,) quaternion x, y, z, w
    goal: np.ndarray  # (3,)
    reference_path: np.ndarray  # (R, 3) sparse waypoints
    goal_radius: float = 3.0
    language: str | None = None
    geodesic_distance: float | None = None
    gt_locations: np.ndarray | None = None  # (G, 3) dense reference (nDTW)
    gt_actions: list[int] = field(default_factory=list)

    @property
    def dense_reference(self) -> np.ndarray:
        """The nDTW reference: the `_gt` locations where present, else the sparse reference path."""
        return self.gt_locations if self.gt_locations is not None else self.reference_path

"""VLN-CE in Habitat (MP3D scenes, habitat-sim 0.2.4 driven directly): the R2R-CE / RxR-CE task
semantics of VLN-CE and StreamVLN (STOP, MOVE_FORWARD 0.25 m, TURN_LEFT / TURN_RIGHT 15 degrees,
sliding along walls, 500 steps, agent 1.5 m tall with radius 0.1 m, camera at 1.25 m) with the camera
of the evaluated model: StreamVLN 640x480 at hfov 79, NaVILA 512x512 at hfov 90. Geodesic distances
come from habitat-sim's pathfinder on the scene's navmesh. habitat_sim is imported when the env is built."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..episode import Episode
from ..paths import ROOT
from .base import FORWARD_M, TURN_DEG, VLNEnv, register_env

PRESETS = {"streamvln": {"width": 640, "height": 480, "hfov": 79}, "navila": {"width": 512, "height": 512, "hfov": 90}}
ACTIONS = {1: "move_forward", 2: "turn_left", 3: "turn_right"}
INSTALL_HINT = (
    "env=habitat needs habitat-sim 0.2.4 (headless, with bullet): build it for this Python with "
    "`git clone --branch v0.2.4 https://github.com/facebookresearch/habitat-sim && cd habitat-sim && "
    "pip install -r requirements.txt && python setup.py install --headless --bullet` "
    "(the conda package `conda install habitat-sim=0.2.4 withbullet headless -c conda-forge -c aihabitat` "
    "exists for Python 3.9 only); see docs/habitat_gpu.md"
)
MP3D_HINT = (
    "get the Matterport3D scenes for Habitat (sign the MP3D terms of use at niessner.github.io/Matterport "
    "to receive download_mp.py, then `python download_mp.py --task habitat -o data/scene_datasets/mp3d`, "
    "as the VLN-CE README describes) and point scenes_dir at the folder holding mp3d/"
)


def _habitat_sim():
    try:
        import habitat_sim
    except ImportError as err:
        raise ImportError(INSTALL_HINT) from err
    return habitat_sim


def camera(preset: str = "streamvln", width: int | None = None, height: int | None = None, hfov: float | None = None):
    """`(width, height, hfov)` of the preset, each overridden where given."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(sorted(PRESETS))}, got {preset!r}")
    p = PRESETS[preset]
    w, h, f = p["width"] if width is None else width, p["height"] if height is None else height, p["hfov"]
    f = f if hfov is None else hfov
    for name, v in (("width", w), ("height", h)):
        if isinstance(v, bool) or not isinstance(v, int) or not 8 <= v <= 4096:
            raise ValueError(f"{name} must be an integer in [8, 4096], got {v!r}")
    if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f < 180:
        raise ValueError(f"hfov must be in (0, 180) degrees, got {f!r}")
    return w, h, float(f)


def unit_rotation(quaternion) -> list[float]:
    """A VLN-CE `[x, y, z, w]` start rotation as a unit quaternion list (habitat-sim's coefficient order)."""
    q = np.asarray(quaternion, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"start_rotation must be 4 finite numbers [x, y, z, w], got {quaternion!r}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"start_rotation must be a unit quaternion [x, y, z, w], got norm {n:.6f}: {quaternion!r}")
    return (q / n).tolist()


def scene_path(scenes_dir: str | Path, scene_id: str) -> Path:
    """The episode's scene file (`scenes_dir/mp3d/{scan}/{scan}.glb`); a missing file names the path."""
    path = Path(scenes_dir) / scene_id
    if not path.is_file():
        raise FileNotFoundError(f"expected the scene of {scene_id!r} at {path}: {MP3D_HINT}")
    return path


def sim_configuration(hs, scene: str, width: int, height: int, hfov: float, **agent):
    """The `habitat_sim.Configuration` of the VLN-CE agent: one RGB camera, VLN-CE's three motions
    (STOP needs no simulator action). `agent`: sensor_height, agent_height, agent_radius,
    allow_sliding, gpu_device_id, forward_step, turn_angle."""
    sim_cfg = hs.SimulatorConfiguration()
    sim_cfg.scene_id = scene
    sim_cfg.gpu_device_id = agent["gpu_device_id"]
    sim_cfg.allow_sliding = agent["allow_sliding"]
    sim_cfg.enable_physics = False
    rgb = hs.CameraSensorSpec()
    rgb.uuid = "rgb"
    rgb.sensor_type = hs.SensorType.COLOR
    rgb.sensor_subtype = hs.SensorSubType.PINHOLE
    rgb.resolution = [height, width]
    rgb.position = [0.0, agent["sensor_height"], 0.0]
    rgb.hfov = hfov
    agent_cfg = hs.AgentConfiguration()
    agent_cfg.height, agent_cfg.radius = agent["agent_height"], agent["agent_radius"]
    agent_cfg.sensor_specifications = [rgb]
    agent_cfg.action_space = {
        "move_forward": hs.ActionSpec("move_forward", hs.ActuationSpec(amount=agent["forward_step"])),
        "turn_left": hs.ActionSpec("turn_left", hs.ActuationSpec(amount=agent["turn_angle"])),
        "turn_right": hs.ActionSpec("turn_right", hs.ActuationSpec(amount=agent["turn_angle"])),
    }
    return hs.Configuration(sim_cfg, [agent_cfg])


@register_env("habitat")
class HabitatVLN(VLNEnv):
    """The environment (see `VLNEnv`) in a Habitat scene: `reset(episode)` loads the episode's scene
    (kept while consecutive episodes share it) and places the agent at the start pose; `position` is
    the agent's base (navmesh height), `geodesic(p)` the navmesh shortest-path length to the goal
    (`inf` where no path exists, as habitat-lab). Relative `scenes_dir` is taken from the repository root."""

    def __init__(
        self,
        scenes_dir: str = "data/scene_datasets",
        preset: str = "streamvln",
        width: int | None = None,
        height: int | None = None,
        hfov: float | None = None,
        sensor_height: float = 1.25,
        agent_height: float = 1.5,
        agent_radius: float = 0.1,
        allow_sliding: bool = True,
        gpu_device_id: int = 0,
        max_steps: int = 500,
        success_distance: float = 3.0,
    ):
        self.width, self.height, self.hfov = camera(preset, width, height, hfov)
        super().__init__(max_steps, min(self.width, self.height), success_distance)
        for name, v in (("sensor_height", sensor_height), ("agent_height", agent_height)):
            if not 0 < v <= 3:
                raise ValueError(f"{name} must be in (0, 3] metres, got {v!r}")
        if not 0 < agent_radius <= 1:
            raise ValueError(f"agent_radius must be in (0, 1] metres, got {agent_radius!r}")
        if isinstance(gpu_device_id, bool) or not isinstance(gpu_device_id, int) or gpu_device_id < 0:
            raise ValueError(f"gpu_device_id must be an integer >= 0, got {gpu_device_id!r}")
        self.scenes_dir = Path(scenes_dir) if Path(scenes_dir).is_absolute() else ROOT / scenes_dir
        self.agent = {
            "sensor_height": float(sensor_height),
            "agent_height": float(agent_height),
            "agent_radius": float(agent_radius),
            "allow_sliding": bool(allow_sliding),
            "gpu_device_id": gpu_device_id,
            "forward_step": FORWARD_M,
            "turn_angle": TURN_DEG,
        }
        self.hs = _habitat_sim()
        self.sim, self.scene, self.goal, self._rgb = None, None, None, None

    def _load(self, scene: str) -> None:
        cfg = sim_configuration(self.hs, scene, self.width, self.height, self.hfov, **self.agent)
        if self.sim is None:
            self.sim = self.hs.Simulator(cfg)
        else:  # as habitat-lab: keep the GL context, swap the scene
            self.sim.close(destroy=False)
            self.sim.reconfigure(cfg)
        if not self.sim.pathfinder.is_loaded:
            raise RuntimeError(
                f"habitat-sim has no navmesh for {scene} (expected {Path(scene).with_suffix('.navmesh')})"
            )
        self.scene = scene

    def _start(self, episode: Episode) -> None:
        scene = str(scene_path(self.scenes_dir, episode.scene_id))
        rotation = unit_rotation(episode.start_rotation)
        start = np.asarray(episode.start_position, dtype=np.float64)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_position must be 3 finite numbers, got {episode.start_position!r}")
        if scene != self.scene:
            self._load(scene)
        state = self.hs.AgentState()
        state.position, state.rotation = start.astype(np.float32), rotation
        self.sim.get_agent(0).set_state(state, reset_sensors=True)
        self.goal = np.asarray(episode.goal, dtype=np.float64)
        self._rgb = None

    @property
    def position(self) -> np.ndarray:
        if self.sim is None:
            raise RuntimeError("no episode yet; call reset()")
        return np.asarray(self.sim.get_agent(0).get_state().position, dtype=np.float64)

    def geodesic(self, p: np.ndarray) -> float:
        """Navmesh shortest-path distance from `p` to the episode goal."""
        if self.goal is None:
            raise RuntimeError("no episode yet; call reset()")
        path = self.hs.ShortestPath()
        path.requested_start = np.asarray(p, dtype=np.float32)
        path.requested_end = self.goal.astype(np.float32)
        self.sim.pathfinder.find_path(path)
        return float(path.geodesic_distance)

    def _move(self, action: int) -> None:
        self._rgb = self.sim.step(ACTIONS[action])["rgb"]

    def observe(self) -> np.ndarray:
        """The RGB frame `(height, width, 3)` uint8 (habitat-sim renders RGBA; alpha dropped)."""
        if self._rgb is None:
            self._rgb = self.sim.get_sensor_observations()["rgb"]
        return np.ascontiguousarray(np.asarray(self._rgb)[..., :3], dtype=np.uint8)

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
        self.sim, self.scene = None, None

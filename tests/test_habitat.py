"""env=habitat: presets, rotations, error messages, and the habitat-sim wiring against a fake
`habitat_sim` module; the real-simulator test skips without habitat_sim and an MP3D scene."""

import inspect
import math
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from eval.datasets import load_episodes
from eval.envs import build_env
from eval.envs.base import yaw_of
from eval.envs.habitat import HabitatVLN, camera, scene_path, unit_rotation

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "eval/data/r2r_vlnce_v1-3_preprocessed_val_unseen_sample.json"
SAMPLE_GT = ROOT / "eval/data/r2r_vlnce_v1-3_preprocessed_val_unseen_gt_sample.json"


def _quat_mul(a, b):
    """Hamilton product of [x, y, z, w] quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]


class _Rotation:
    def __init__(self, xyzw):
        self.x, self.y, self.z, self.w = (float(v) for v in xyzw)


def fake_habitat_sim(log: dict) -> types.ModuleType:
    """A stand-in for the parts of habitat_sim 0.2.4 the adapter uses: kinematic motion on a flat
    floor, frames that encode the step count, euclidean 'geodesics', and a log of every call."""
    hs = types.ModuleType("habitat_sim")

    class Attrs:
        def __init__(self, **kw):
            self.__dict__.update(kw)

    class SimulatorConfiguration(Attrs):
        pass

    class CameraSensorSpec(Attrs):
        pass

    class AgentConfiguration(Attrs):
        pass

    class AgentState(Attrs):
        pass

    class ShortestPath(Attrs):
        pass

    class ActuationSpec(Attrs):
        pass

    class ActionSpec:
        def __init__(self, name, actuation=None):
            self.name, self.actuation = name, actuation

    class Configuration:
        def __init__(self, sim_cfg, agents):
            self.sim_cfg, self.agents = sim_cfg, agents

    class PathFinder:
        is_loaded = True

        def find_path(self, path):
            log["paths"].append((np.array(path.requested_start), np.array(path.requested_end)))
            path.geodesic_distance = float(np.linalg.norm(path.requested_start - path.requested_end)) + 1.0
            return True

    class Agent:
        def __init__(self, sim):
            self.sim, self.pos, self.rot = sim, np.zeros(3), [0.0, 0.0, 0.0, 1.0]

        def set_state(self, state, reset_sensors=True):
            log["set_state"].append((np.array(state.position), list(state.rotation), reset_sensors))
            self.pos, self.rot = np.array(state.position, dtype=np.float64), list(state.rotation)

        def get_state(self):
            return AgentState(position=self.pos.astype(np.float32), rotation=_Rotation(self.rot))

    class Simulator:
        def __init__(self, config):
            log["created"].append(config)
            self.config, self.pathfinder, self.agent, self.frames = config, PathFinder(), Agent(self), 0

        def reconfigure(self, config):
            log["reconfigured"].append(config)
            self.config = config

        def close(self, destroy=True):
            log["closed"].append(destroy)

        def get_agent(self, agent_id):
            assert agent_id == 0
            return self.agent

        def get_sensor_observations(self):
            spec = self.config.agents[0].sensor_specifications[0]
            h, w = spec.resolution
            frame = np.full((h, w, 4), 255, dtype=np.uint8)
            frame[..., 0] = self.frames % 256
            return {spec.uuid: frame}

        def step(self, name):
            log["steps"].append(name)
            amount = self.config.agents[0].action_space[name].actuation.amount
            if name == "move_forward":  # habitat: the agent looks along -z of its frame
                yaw = yaw_of(self.agent.rot)
                self.agent.pos = self.agent.pos + amount * np.array([-math.sin(yaw), 0.0, -math.cos(yaw)])
            else:
                half = math.radians(amount if name == "turn_left" else -amount) / 2
                self.agent.rot = _quat_mul([0.0, math.sin(half), 0.0, math.cos(half)], self.agent.rot)
            self.frames += 1
            return self.get_sensor_observations()

    for cls in (
        SimulatorConfiguration,
        CameraSensorSpec,
        AgentConfiguration,
        AgentState,
        ShortestPath,
        ActuationSpec,
        ActionSpec,
        Configuration,
        Simulator,
    ):
        setattr(hs, cls.__name__, cls)
    hs.SensorType = types.SimpleNamespace(COLOR="COLOR")
    hs.SensorSubType = types.SimpleNamespace(PINHOLE="PINHOLE")
    return hs


@pytest.fixture
def fake(monkeypatch):
    log = {k: [] for k in ("created", "reconfigured", "closed", "set_state", "steps", "paths")}
    monkeypatch.setitem(sys.modules, "habitat_sim", fake_habitat_sim(log))
    return log


@pytest.fixture
def episodes(tmp_path):
    """The shipped R2R-CE episodes, with empty scene files under tmp_path for their scans."""
    eps = load_episodes(SAMPLE, SAMPLE_GT)
    for e in eps:
        p = tmp_path / e.scene_id
        p.parent.mkdir(parents=True, exist_ok=True)
        p.touch()
    return eps


def test_camera_presets_and_overrides():
    assert camera("streamvln") == (640, 480, 79.0)
    assert camera("navila") == (512, 512, 90.0)
    assert camera("streamvln", width=320, hfov=90) == (320, 480, 90.0)
    with pytest.raises(ValueError, match="preset must be one of navila, streamvln, got 'vlnce'"):
        camera("vlnce")
    with pytest.raises(ValueError, match=r"width must be an integer in \[8, 4096\], got 4"):
        camera("navila", width=4)
    with pytest.raises(ValueError, match=r"height must be an integer in \[8, 4096\], got 480.5"):
        camera("navila", height=480.5)
    with pytest.raises(ValueError, match=r"hfov must be in \(0, 180\) degrees, got 180"):
        camera("navila", hfov=180)


def test_unit_rotation_keeps_vlnce_xyzw_order():
    q = [-0.0, 0.49999999999999983, 0.0, 0.8660254037844387]  # first shipped R2R-CE episode
    r = unit_rotation(q)
    assert r == pytest.approx(q, abs=1e-12) and np.linalg.norm(r) == pytest.approx(1.0, abs=1e-15)
    assert math.degrees(yaw_of(np.array(r))) == pytest.approx(60.0)
    assert unit_rotation([0, 1.0005, 0, 0]) == pytest.approx([0, 1, 0, 0], abs=1e-15)
    with pytest.raises(ValueError, match="start_rotation must be 4 finite numbers"):
        unit_rotation([0, 0, 1])
    with pytest.raises(ValueError, match="start_rotation must be 4 finite numbers"):
        unit_rotation([0, float("nan"), 0, 1])
    with pytest.raises(ValueError, match="unit quaternion .* norm 2.000000"):
        unit_rotation([0, 0, 0, 2])


def test_missing_scene_names_the_path_and_how_to_get_mp3d(tmp_path):
    with pytest.raises(FileNotFoundError) as err:
        scene_path(tmp_path, "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb")
    msg = str(err.value)
    assert str(tmp_path / "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb") in msg and "download_mp.py" in msg
    assert "--task habitat" in msg and "VLN-CE" in msg


def test_without_habitat_sim_building_fails_with_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "habitat_sim", None)  # makes `import habitat_sim` raise ImportError
    with pytest.raises(ImportError) as err:
        build_env("habitat")
    msg = str(err.value)
    assert "conda install habitat-sim=0.2.4 withbullet headless -c conda-forge -c aihabitat" in msg
    assert "git clone --branch v0.2.4 https://github.com/facebookresearch/habitat-sim" in msg


def test_registry_is_lazy_and_lists_habitat():
    code = "import sys, eval.envs; print('habitat_sim' in sys.modules, sorted(eval.envs.ENVS))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False ['habitat', 'kinematic', 'miniworld']"
    with pytest.raises(KeyError, match="valid names: habitat, kinematic, miniworld"):
        build_env("habitat-lab")


def test_conf_env_habitat_matches_the_constructor_and_follows_the_model(monkeypatch):
    from hydra import compose, initialize_config_dir

    monkeypatch.delenv("LOCAL_RANK", raising=False)

    params = inspect.signature(HabitatVLN).parameters
    for model in ("streamvln", "navila"):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose(config_name="config", overrides=["env=habitat", "dataset=r2r", f"model={model}"])
        env = OmegaConf.to_container(cfg.env, resolve=True)
        assert env.pop("name") == "habitat" and env.pop("preset") == model
        assert set(env) == set(params) - {"preset"}
        assert all(env[k] == params[k].default for k in env)
    monkeypatch.setenv("LOCAL_RANK", "3")  # torchrun: each rank renders on its own GPU
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["env=habitat"])
    assert OmegaConf.to_container(cfg.env, resolve=True)["gpu_device_id"] == 3


def test_bad_arguments_name_the_argument(fake):
    for kw, msg in [
        ({"sensor_height": 0}, r"sensor_height must be in \(0, 3\] metres, got 0"),
        ({"agent_radius": -0.1}, r"agent_radius must be in \(0, 1\] metres, got -0.1"),
        ({"gpu_device_id": -1}, "gpu_device_id must be an integer >= 0, got -1"),
        ({"max_steps": 0}, "max_steps must be >= 1"),
    ]:
        with pytest.raises(ValueError, match=msg):
            HabitatVLN(**kw)


def test_simulator_configuration_and_start_state(fake, episodes, tmp_path):
    env = build_env("habitat", scenes_dir=str(tmp_path))
    e = episodes[0]
    obs = env.reset(e)
    assert obs.shape == (480, 640, 3) and obs.dtype == np.uint8 and obs.flags.c_contiguous
    (cfg,) = fake["created"]
    assert cfg.sim_cfg.scene_id == str(tmp_path / e.scene_id)
    assert cfg.sim_cfg.allow_sliding is True and cfg.sim_cfg.gpu_device_id == 0 and cfg.sim_cfg.enable_physics is False
    (agent,) = cfg.agents
    assert (agent.height, agent.radius) == (1.5, 0.1)
    (rgb,) = agent.sensor_specifications
    assert (rgb.uuid, rgb.sensor_type, rgb.sensor_subtype) == ("rgb", "COLOR", "PINHOLE")
    assert rgb.resolution == [480, 640] and rgb.position == [0.0, 1.25, 0.0] and rgb.hfov == 79.0
    space = {k: (v.name, v.actuation.amount) for k, v in agent.action_space.items()}
    assert space == {
        "move_forward": ("move_forward", 0.25),
        "turn_left": ("turn_left", 15.0),
        "turn_right": ("turn_right", 15.0),
    }
    ((pos, rot, reset_sensors),) = fake["set_state"]
    assert pos.dtype == np.float32 and pos == pytest.approx(e.start_position, abs=1e-6)
    assert rot == pytest.approx(list(e.start_rotation), abs=1e-12) and reset_sensors is True
    assert env.position == pytest.approx(e.start_position, abs=1e-6)


def test_actions_drive_the_simulator_and_stop_does_not(fake, episodes, tmp_path):
    env = HabitatVLN(scenes_dir=str(tmp_path), max_steps=6)
    e = episodes[0]
    env.reset(e)
    start = env.position
    obs = env.step(1)
    assert fake["steps"] == ["move_forward"] and obs[0, 0].tolist() == [1, 255, 255]
    yaw = math.radians(60.0)  # the episode's heading: forward is (-sin yaw, 0, -cos yaw)
    assert env.position - start == pytest.approx([-0.25 * math.sin(yaw), 0.0, -0.25 * math.cos(yaw)], abs=1e-6)
    env.step(2)
    env.step(3)
    env.step(3)
    assert fake["steps"] == ["move_forward", "turn_left", "turn_right", "turn_right"]
    state = env.sim.get_agent(0).get_state().rotation
    assert math.degrees(2 * math.atan2(state.y, state.w)) == pytest.approx(45.0)
    obs = env.step(0)
    assert fake["steps"] == ["move_forward", "turn_left", "turn_right", "turn_right"]
    assert env.stop_called and env.done and env.steps == 5 and obs[0, 0, 0] == 4
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(1)
    env.reset(e)
    with pytest.raises(ValueError, match="action must be"):
        env.step(4)


def test_step_limit_without_stop(fake, episodes, tmp_path):
    env = HabitatVLN(scenes_dir=str(tmp_path), max_steps=3)
    env.reset(episodes[0])
    for _ in range(3):
        env.step(2)
    assert env.done and not env.stop_called and fake["steps"] == ["turn_left"] * 3


def test_geodesic_asks_the_pathfinder_for_the_goal(fake, episodes, tmp_path):
    env = HabitatVLN(scenes_dir=str(tmp_path))
    with pytest.raises(RuntimeError, match="call reset"):
        env.geodesic(np.zeros(3))
    e = episodes[0]
    env.reset(e)
    p = np.array([1.0, 0.2, -3.0])
    assert env.geodesic(p) == pytest.approx(float(np.linalg.norm(p - e.goal)) + 1.0, abs=1e-5)
    ((start, end),) = fake["paths"]
    assert start.dtype == np.float32 and start == pytest.approx(p) and end == pytest.approx(e.goal, abs=1e-5)


def test_scene_is_kept_within_a_scan_and_swapped_across(fake, episodes, tmp_path):
    env = HabitatVLN(scenes_dir=str(tmp_path), preset="navila")
    first = episodes[0]
    same = next(e for e in episodes[1:] if e.scene_id == first.scene_id)
    other = next(e for e in episodes if e.scene_id != first.scene_id)
    assert env.reset(first).shape == (512, 512, 3)
    env.reset(same)
    assert len(fake["created"]) == 1 and fake["reconfigured"] == []
    env.reset(other)
    assert len(fake["created"]) == 1 and fake["closed"] == [False]
    (cfg,) = fake["reconfigured"]
    assert cfg.sim_cfg.scene_id == str(tmp_path / other.scene_id) and cfg.agents[0].sensor_specifications[0].hfov == 90
    env.close()
    assert fake["closed"] == [False, True] and env.sim is None


def test_missing_scene_at_reset(fake, tmp_path):
    env = HabitatVLN(scenes_dir=str(tmp_path))
    e = load_episodes(SAMPLE)[0]
    with pytest.raises(FileNotFoundError, match="download_mp.py"):
        env.reset(e)
    assert fake["created"] == []


def test_real_habitat_sim_on_an_mp3d_scene():
    pytest.importorskip("habitat_sim", reason="habitat_sim is not installed (see docs/habitat_gpu.md)")
    env = HabitatVLN()
    episodes = [e for e in load_episodes(SAMPLE, SAMPLE_GT) if (env.scenes_dir / e.scene_id).is_file()]
    if not episodes:
        pytest.skip(f"no MP3D scene of the shipped episodes under {env.scenes_dir}")
    e = episodes[0]
    obs = env.reset(e)
    assert obs.shape == (480, 640, 3) and obs.dtype == np.uint8 and obs.std() > 0
    assert env.position == pytest.approx(e.start_position, abs=1e-3)
    assert env.geodesic(env.position) == pytest.approx(e.geodesic_distance, rel=0.05)
    before = env.position
    env.step(1)
    assert np.linalg.norm(env.position - before) <= 0.25 + 1e-4
    env.close()

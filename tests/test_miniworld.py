"""Embedded MiniWorld benchmark: deterministic episodes in the VLN-CE schema, geodesics, the expert."""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rendering import skip_unless_miniworld_renders

from eval.envs.miniworld import (
    GOAL_PHRASES,
    LANDMARKS,
    Grid,
    House,
    Landmark,
    describe_path,
    generate_episodes,
    load_miniworld,
    make_house,
    room_signs,
)
from eval.metrics import episode_metrics


def test_generation_is_deterministic_and_in_vlnce_schema():
    a, b = generate_episodes("val_unseen", 4), generate_episodes("val_unseen", 4)
    assert a == b
    ep = a[0]
    assert {
        "episode_id",
        "scene_id",
        "start_position",
        "start_rotation",
        "goals",
        "reference_path",
        "instruction",
    } <= set(ep)
    assert ep["scene_id"] == "miniworld/house_1000000" and ep["instruction"]["instruction_text"].endswith(".")
    assert generate_episodes("train", 1)[0]["scene_id"] == "miniworld/house_0"
    with pytest.raises(ValueError, match="split"):
        generate_episodes("test", 1)


def test_geodesic_is_at_least_euclidean():
    house = make_house(7)
    grid = Grid(house)
    lm = house.landmarks[-1]
    gx, gz = grid.nearest_free(lm.x, lm.z)
    field = grid.distance_field(gx, gz)
    x0, x1, z0, z1 = house.rooms[0]
    sx, sz = grid.nearest_free((x0 + x1) / 2, 0.0)
    d = field[grid.cell(sx, sz)]
    assert np.isfinite(d) and d >= np.hypot(gx - sx, gz - sz) - 0.2


@pytest.mark.slow
def test_expert_reaches_the_goal_in_miniworld():
    from eval.envs.miniworld import MiniWorldVLN

    skip_unless_miniworld_renders()
    env = MiniWorldVLN(image_size=32)
    episodes = load_miniworld("val_unseen", 4) + load_miniworld("val_unseen", 3, "rxr")
    wins = []
    for e in episodes:
        obs = env.reset(e)
        assert obs.shape == (32, 32, 3)
        pos = [env.position]
        while not env.done:
            env.step(env.expert_action())
            pos.append(env.position)
        m = episode_metrics(np.stack(pos), e.dense_reference, e.goal, env.stop_called, distance_to_goal=env.geodesic)
        wins.append(m["success"])
    assert np.mean(wins) == 1.0  # 96 of 96 episodes (3 splits x 2 styles x 16) when checked by hand


def test_one_world_serves_every_house_and_renders_as_a_fresh_one():
    from eval.envs.miniworld import MiniWorldVLN

    skip_unless_miniworld_renders()
    env = MiniWorldVLN(image_size=32)
    episodes = load_miniworld("val_unseen", 7)  # three houses
    first = env.reset(episodes[6])
    world = env.world
    env.reset(episodes[0])
    env.step(1)
    again = env.reset(episodes[6])
    assert env.world is world and np.array_equal(first, again)
    fresh = MiniWorldVLN(image_size=32).reset(episodes[3])
    assert np.array_equal(env.reset(episodes[3]), fresh) and not np.array_equal(fresh, first)


def test_a_deferred_frame_renders_the_pixels_of_its_step_and_only_within_its_episode():
    from eval.envs.miniworld import MiniWorldVLN

    skip_unless_miniworld_renders()
    env = MiniWorldVLN(image_size=32)
    episodes = load_miniworld("val_unseen", 4)
    env.reset(episodes[0])
    eager, deferred = [], []
    for action in [1, 2, 1, 1, 3, 1]:
        deferred.append(env.step(action, deferred=True))
        eager.append(env.observe())
    position = env.position
    assert all(np.array_equal(d(), e) for d, e in zip(reversed(deferred), reversed(eager)))  # any order, any time
    assert np.array_equal(env.position, position) and np.array_equal(env.observe(), eager[-1])  # pose put back
    assert len({e.tobytes() for e in eager}) == 4  # two forward steps meet a wall
    env.reset(episodes[3])
    with pytest.raises(RuntimeError, match="after its episode ended"):
        deferred[0]()


def test_the_camera_is_set_on_every_episode_and_checked():
    from eval.envs.miniworld import MiniWorldVLN

    episodes = load_miniworld("val_unseen", 4)  # two houses
    skip_unless_miniworld_renders()
    own = MiniWorldVLN(image_size=32, camera_height=1.5, hfov=60).reset(episodes[0])  # MiniWorld's camera
    env = MiniWorldVLN(image_size=32)  # StreamVLN's
    low = env.reset(episodes[0])
    env.reset(episodes[3])  # another house: MiniWorld makes a new agent
    agent = env.world.agent
    assert (agent.cam_height, agent.cam_fov_y) == (1.25, 79.0) and not np.array_equal(low, own)
    assert np.array_equal(env.reset(episodes[0]), low)
    with pytest.raises(ValueError, match="camera_height must be in \\(0, 2.74\\) m .* got 3.0"):
        MiniWorldVLN(camera_height=3.0)
    with pytest.raises(ValueError, match="hfov must be in \\(0, 180\\) degrees, got 180"):
        MiniWorldVLN(hfov=180)


def test_houses_have_3_to_6_connected_rooms_and_two_distinct_landmarks_each():
    counts = set()
    for seed in range(60):
        house = make_house(seed)
        n = len(house.rooms)
        counts.add(n)
        assert 3 <= n <= 6 and len(house.doors) == n - 1 and 6 <= len(house.landmarks) <= 2 * n
        assert len({lm.words for lm in house.landmarks}) == len(house.landmarks)
        assert len(set(house.walls)) == n and len(set(house.floors)) == n
        assert Grid(house, 0.55).connected()
        for a, b, axis, c in house.doors:  # the doorway lies inside both rooms' shared wall
            lo, hi = (2, 3) if axis == "x" else (0, 1)
            assert (
                max(house.rooms[a][lo], house.rooms[b][lo]) + 0.75
                <= c
                <= min(house.rooms[a][hi], house.rooms[b][hi]) - 0.75
            )
        for lm in house.landmarks:
            x0, x1, z0, z1 = house.rooms[lm.room]
            assert x0 + lm.radius <= lm.x <= x1 - lm.radius and z0 + lm.radius <= lm.z <= z1 - lm.radius
    assert counts == {3, 4, 5, 6}


def test_r2r_and_rxr_episodes_have_their_lengths_waypoints_and_instruction_sizes():
    r2r, rxr = generate_episodes("val_unseen", 12, "r2r"), generate_episodes("val_unseen", 12, "rxr")
    d2 = np.array([e["info"]["geodesic_distance"] for e in r2r])
    dx = np.array([e["info"]["geodesic_distance"] for e in rxr])
    assert np.all((d2 >= 6.0) & (d2 <= 12.0)) and 8.0 <= d2.mean() <= 10.5 and dx.mean() > 12.0
    assert all(5 <= len(e["reference_path"]) <= 7 for e in r2r)
    w2 = np.mean([len(e["instruction"]["instruction_text"].split()) for e in r2r])
    wx = np.mean([len(e["instruction"]["instruction_text"].split()) for e in rxr])
    assert 20 <= w2 <= 35 and wx > 3 * w2
    for e in r2r + rxr:  # the reference starts at the start and ends at the goal's side
        ref = np.array(e["reference_path"])
        assert np.allclose(ref[0], e["start_position"]) and np.allclose(ref[-1], e["gt"]["locations"][-1])
        assert np.linalg.norm(ref[-1] - np.array(e["goals"][0]["position"])) < 1.2  # the expert stops within 1 m (grid)


def two_rooms():
    lms = [
        Landmark("barrel", None, 2.0, 0.6, 0, 0.0),
        Landmark("box", "red", 7.0, 3.2, 1, 0.0),
        Landmark("cone", None, 8.0, 0.5, 1, 0.0),
    ]
    return House([(0.0, 4.0, 0.0, 4.0), (4.2, 9.2, 0.0, 4.0)], ["kitchen", "office"], [(0, 1, "x", 2.0)], lms,
                 ["brick_wall", "drywall"], ["wood", "asphalt"])  # fmt: skip


def test_describe_path_names_rooms_turns_passed_landmarks_and_goal():
    house = two_rooms()
    path = np.array([[1.0 + 0.25 * i, 0.0, 2.0] for i in range(21)] + [[6.0, 0.0, 2.0 + 0.25 * i] for i in range(1, 5)])
    goal = house.landmarks[1]
    rng = np.random.default_rng(0)
    text = describe_path(house, path, heading=math.pi / 2, goal=goal, style="r2r", rng=rng)
    verb = ["walk out of", "exit", "leave"][int(np.random.default_rng(0).integers(3))]
    # facing north (heading pi/2), walking east: a right turn; the barrel (z 0.6, north) is on the left
    assert text == f"Turn right and {verb} the kitchen past the barrel. Enter the office and stop next to the red box."
    long = describe_path(house, path, heading=0.0, goal=goal, style="rxr", rng=rng)
    assert long.startswith("You are standing in the kitchen, the room with brick walls and a wooden floor.")
    assert "Walk straight ahead about 3 metres to the doorway, passing the barrel on your left." in long
    assert "you will see the red box, not far from the traffic cone" in long and long.endswith("That is your goal.")


def test_signs_avoid_doorways():
    house = two_rooms()
    signs = room_signs(house)
    assert [t for _, _, t in signs] == ["KITCHEN", "OFFICE"]
    assert signs[0][0] == [2.0, 1.9, 0.0] and signs[0][1] == -math.pi / 2  # north wall, facing south (+z)
    blocked = House(house.rooms, house.names, [(0, 1, "x", 2.0)], [], house.walls, house.floors)
    assert all(abs(pos[0] - 4.0) > 1e-6 or abs(pos[2] - 2.0) > 1.25 for pos, _, _ in room_signs(blocked))


def test_landmark_radii_match_the_miniworld_entities():
    from eval.envs.miniworld.rendering import _miniworld

    skip_unless_miniworld_renders()
    mw, entity = _miniworld()

    class World(mw.MiniWorldEnv):
        def _gen_world(self):
            self.add_rect_room(0, 4, 0, 4)
            self.place_agent()

    World(obs_width=16, obs_height=16).reset(seed=0)
    for kind, (size, radius, _) in LANDMARKS.items():
        if kind in ("box", "ball", "key"):
            ent = {"box": entity.Box, "ball": entity.Ball, "key": entity.Key}[kind](color="red")
        else:
            ent = entity.MeshEnt(mesh_name=kind, height=size)
        assert abs(ent.radius - radius) < 0.01, kind


def test_goal_style_starts_in_the_landmarks_room_and_names_it():
    eps = generate_episodes("train", 9, "goal")
    for e in eps:
        house = make_house(int(e["scene_id"].rsplit("_", 1)[-1]))
        start, goal = e["start_position"], e["goals"][0]["position"]
        assert house.room_at(start[0], start[2]) == house.room_at(goal[0], goal[2])
        words = e["instruction"]["instruction_text"]
        assert any(words == p.format(lm.words) for lm in house.landmarks for p in GOAL_PHRASES)
    assert np.mean([e["info"]["geodesic_distance"] for e in eps]) > 3.0


def _miniworld_texture(name: str) -> str:
    """The path of one of MiniWorld's textures (call after `skip_unless_miniworld_renders`)."""
    from pathlib import Path

    import miniworld.opengl

    return str(Path(miniworld.opengl.__file__).parent / "textures" / name)


@pytest.mark.parametrize("name", ["cardboard_4.png", "water_3.png", "logo_mila_1.png"])  # RGB, palette, RGBA 1024x510
def test_texture_rows_give_the_rgb_pyglet_decodes(name):
    from eval.envs.miniworld import texture_rows

    skip_unless_miniworld_renders()  # sets pyglet up headless
    import pyglet

    path = _miniworld_texture(name)
    img = pyglet.image.load(path)  # pyglet's own decoding and conversion (what MiniWorld uploads)
    ref = np.frombuffer(img.get_image_data().get_data("RGBA", img.width * 4), np.uint8)
    ref = ref.reshape(img.height, img.width, 4)
    rows = texture_rows(path)
    assert rows.shape == ref.shape and rows.dtype == np.uint8
    np.testing.assert_array_equal(rows[..., :3], ref[..., :3])  # GL_RGB textures drop the alpha channel


def test_the_texture_loader_uploads_the_image_rows_with_mipmaps():
    from pyglet import gl

    from eval.envs.miniworld import MiniWorldVLN, texture_rows
    from eval.envs.miniworld.rendering import _load_texture

    skip_unless_miniworld_renders()
    MiniWorldVLN(image_size=16).reset(load_miniworld("val_unseen", 1)[0])  # a current GL context
    path = _miniworld_texture("logo_mila_1.png")
    tex = _load_texture(None, path)
    height, width = texture_rows(path).shape[:2]
    assert (tex.target, tex.width, tex.height) == (gl.GL_TEXTURE_2D, width, height)
    gl.glBindTexture(gl.GL_TEXTURE_2D, tex.id)
    gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
    buf = (gl.GLubyte * (width * height * 3))()
    gl.glGetTexImage(gl.GL_TEXTURE_2D, 0, gl.GL_RGB, gl.GL_UNSIGNED_BYTE, buf)
    level = gl.GLint()
    gl.glGetTexParameteriv(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, level)
    gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
    got = np.frombuffer(bytes(buf), np.uint8).reshape(height, width, 3)
    np.testing.assert_array_equal(got, texture_rows(path)[..., :3])
    assert level.value == gl.GL_LINEAR_MIPMAP_LINEAR


_FRAMES = """
import hashlib
import numpy as np
from eval.envs.miniworld import MiniWorldVLN, load_miniworld
env = MiniWorldVLN(image_size=48)
frames = [env.reset(load_miniworld("val_unseen", 1)[0])] + [env.step(a) for a in (1, 2, 1, 3)]
import pyglet.gl.lib  # imported by the env
print(pyglet.gl.lib._debug_gl, hashlib.md5(np.stack(frames).tobytes()).hexdigest())
"""


@pytest.mark.slow
def test_gl_error_checks_are_off_unless_asked_for_and_the_frames_stay_the_same():
    skip_unless_miniworld_renders()
    root = Path(__file__).resolve().parents[1]
    runs = {}
    for asked in (None, "true"):
        env = {k: v for k, v in os.environ.items() if k != "PYGLET_DEBUG_GL"}
        env.update({} if asked is None else {"PYGLET_DEBUG_GL": asked})
        out = subprocess.run([sys.executable, "-c", _FRAMES], cwd=root, env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        flag, digest = out.stdout.split()[-2:]
        runs[asked] = (flag, digest)
    assert runs[None][0] == "False" and runs["true"][0] == "True"
    assert runs[None][1] == runs["true"][1]

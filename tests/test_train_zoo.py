"""The zoo trainer: expert chunk labels, target tokens, and a loss whose minimiser the agent then executes."""

import json

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from models.streamvln import StreamVLN, parse_actions
from tools.train_zoo import Rollout, Teacher, batch_loss, fit, target_ids


def test_target_tokens_parse_back_to_the_chunk():
    m = StreamVLN.from_preset("zoo_miniworld")
    for chunk in ([1, 1, 2, 3], [3, 0], [0]):
        ids = target_ids(m, chunk)
        assert ids[-1] == m.end_id and parse_actions(m.tokenizer.decode(ids)) == chunk


def test_fitting_two_calls_makes_the_agent_execute_them():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (9, 112, 112, 3), dtype=np.uint8)
    ro = Rollout("go to the red box and stop.", frames, [(0, [1, 1, 2, 3]), (4, [3, 3, 1, 0])])
    m = StreamVLN.from_preset("zoo_miniworld", seed=1)
    before = batch_loss(m, [(ro, 0, [1, 1, 2, 3]), (ro, 4, [3, 3, 1, 0])]).item()
    cfg = OmegaConf.create({"batch_size": 2, "lr": 3e-3, "weight_decay": 0.0})
    fit(m, [ro], 60, cfg, np.random.default_rng(0), lambda row: None, deadline=float("inf"))
    after = batch_loss(m, [(ro, 0, [1, 1, 2, 3]), (ro, 4, [3, 3, 1, 0])]).item()
    assert after < 0.05 * before
    m.reset(ro.instruction)
    assert [m.act(f) for f in frames[:8]] == [1, 1, 2, 3, 3, 3, 1, 0]


def _goal_env():
    from eval.envs.miniworld import MiniWorldVLN, load_miniworld

    try:
        env = MiniWorldVLN(image_size=32)
        episode = load_miniworld("train", 1, "goal")[0]
        env.reset(episode)
    except Exception as err:  # no EGL / miniworld on this machine
        pytest.skip(f"MiniWorld cannot render here: {err}")
    return env, episode


def test_teacher_chunk_is_what_the_teacher_then_does_and_restores_the_agent():
    env, _ = _goal_env()
    teacher = Teacher(env, search=True, stop=0.5)
    for _ in range(3):
        teacher.observe()
        env.step(teacher.action())
    pos, heading, seen = env.position.copy(), env.world.agent.dir, teacher.seen
    chunk = teacher.chunk(4)
    assert np.array_equal(env.position, pos) and env.world.agent.dir == heading and teacher.seen == seen
    done = []
    for _ in range(len(chunk)):
        teacher.observe()
        done.append(teacher.action())
        env.step(done[-1])
    assert done == chunk and (len(chunk) == 4 or chunk[-1] == 0)


def test_teacher_searches_left_until_the_goal_is_seen_then_stops_inside_its_radius():
    import math

    from eval.envs.miniworld import _goal_point

    env, episode = _goal_env()
    teacher = Teacher(env, search=True, stop=0.5)
    lm = teacher.landmark
    assert np.allclose(_goal_point(env.expert_grid, env.house, lm), episode.goal)
    agent = env.world.agent
    agent.dir = math.atan2(-(lm.z - agent.pos[2]), lm.x - agent.pos[0]) + math.pi  # facing away
    teacher.seen = False
    turns = 0
    while not (teacher.observe() or teacher.seen):
        assert teacher.action() == 2
        env.step(2)
        turns += 1
    assert 5 <= turns <= 12 and teacher.visible()
    for _ in range(200):
        teacher.observe()
        action = teacher.action()
        if action == 0:
            break
        env.step(action)
    assert action == 0 and env.geodesic(env.position) < 0.5


def test_patch_change_and_the_oracle_keep_the_goal_patches():
    from pruners import TokenBatch
    from tools.zoo_sanity import OraclePruner, patch_change

    a = np.zeros((16, 16, 3), dtype=np.uint8)
    b = a.copy()
    b[0:4, 4:8] = 10  # patch (0, 1) of a 4 x 4 grid
    b[12:16, 12:16, 0] = 200  # patch (3, 3)
    change = patch_change(a, b, 4)
    assert change[1] == 16 * 10 * 3 and change[15] == 16 * 200 and change.sum() == change[1] + change[15]
    with pytest.raises(ValueError, match="patch grid"):
        patch_change(a, b, 5)
    flat = np.zeros(16)
    oracle = OraclePruner([change, flat, change], keep=2)
    oracle.frames = (2, [0, 1])
    sel = oracle.select(TokenBatch(torch.zeros(1, 16, 4), history=torch.zeros(1, 2, 16, 4)))
    assert sel.current.tolist() == [[1, 15]]
    assert sel.history.tolist() == [[1, 15, 16 + 0, 16 + 1]]  # frame 1 changes nowhere: lowest indices


def test_a_batch_scores_each_call_as_it_scores_alone():
    """Right padding without a mask: every call's loss in a batch equals its loss alone."""
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (12, 112, 112, 3), dtype=np.uint8)
    ro = Rollout("go to the red box and stop.", frames, [])
    m = StreamVLN.from_preset("zoo_miniworld", seed=2)
    items = [(ro, 0, [2, 2, 2, 2]), (ro, 9, [1, 0]), (ro, 2, [3, 1, 1, 1])]  # 0, 4 and 2 memory frames
    with torch.no_grad():
        alone = [batch_loss(m, [it]).item() for it in items]
        tokens = [len(target_ids(m, it[2])) for it in items]
        together = batch_loss(m, items).item()
    assert together == pytest.approx(np.dot(alone, tokens) / sum(tokens), rel=1e-5)


def test_a_short_run_rewrites_its_checkpoint_after_every_check(tmp_path):
    from tools.train_zoo import train

    _goal_env()  # skips without MiniWorld rendering
    cfg = OmegaConf.load("conf/train_zoo.yaml")
    cfg.merge_with(
        {
            "stages": [{"style": "goal", "episodes": 3}],
            "bc_epochs": 0.1,
            "dagger_rounds": 1,
            "dagger_steps": 1,
            "dagger_episodes": 2,
            "eval_episodes": 1,
            "max_steps": 6,
            "batch_size": 4,
            "threads": 1,
            "tracker": "none",
        }
    )
    del cfg["hydra"]
    report = train(cfg, tmp_path)
    saved = json.loads((tmp_path / "train.json").read_text())
    assert [len(s["eval"]) for s in saved["stages"]] == [2] and saved["stages"] == report["stages"]
    assert saved["config"]["dagger_steps"] == 1
    model = StreamVLN.from_pretrained(str(tmp_path), dtype="float32")
    assert (model.grid, model.window_size) == (8, 4)

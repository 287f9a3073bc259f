"""The zoo trainer: expert chunk labels, target tokens, and a loss whose minimiser the agent then executes."""

import json

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from rendering import skip_unless_miniworld_renders

from eval.paths import ROOT
from models.streamvln import StreamVLN, parse_actions
from pruners import build_pruner
from zoo import trainer as train_zoo
from zoo.oracle import goal_first
from zoo.trainer import Rollout, Teacher, batch_loss, fit, groups, pruned_view, target_ids, target_logits


def test_target_tokens_parse_back_to_the_chunk():
    m = StreamVLN.from_preset("zoo_miniworld")
    for chunk in ([1, 1, 2, 3], [3, 0], [0]):
        ids = target_ids(m, chunk)
        assert ids[-1] == m.end_id and parse_actions(m.tokenizer.decode(ids)) == chunk


@pytest.mark.slow
def test_fitting_two_calls_makes_the_agent_execute_them():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (9, 112, 112, 3), dtype=np.uint8)
    ro = Rollout("go to the red box and stop.", frames, [(0, [1, 1, 2, 3]), (4, [3, 3, 1, 0])])
    m = StreamVLN.from_preset("zoo_miniworld", seed=1)
    before = batch_loss(m, [(ro, 0, [1, 1, 2, 3]), (ro, 4, [3, 3, 1, 0])]).item()
    cfg = _plain({"batch_size": 2, "lr": 3e-3, "weight_decay": 0.0})
    assert fit(m, [ro], 60, cfg, np.random.default_rng(0), lambda row: None, deadline=float("inf")) == 60
    after = batch_loss(m, [(ro, 0, [1, 1, 2, 3]), (ro, 4, [3, 3, 1, 0])]).item()
    assert after < 0.05 * before
    m.reset(ro.instruction)
    assert [m.act(f) for f in frames[:8]] == [1, 1, 2, 3, 3, 3, 1, 0]
    trained = {k: v.clone() for k, v in m.state_dict().items()}
    assert fit(m, [ro], 5, cfg, np.random.default_rng(0), lambda row: None, deadline=0.0) == 0  # the budget is spent
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in trained.items())


def test_an_averaged_model_takes_in_the_weights_after_every_update():
    """`ema` decay d: the first update copies the weights w1, the second gives d * w1 + (1 - d) * w2."""
    from zoo.trainer import averaged, optimiser

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (5, 112, 112, 3), dtype=np.uint8)
    ro = Rollout("go to the red box and stop.", frames, [(0, [1, 1, 2, 3]), (4, [0])])
    m = StreamVLN.from_preset("zoo_miniworld", seed=1)
    cfg = _plain({"batch_size": 2, "lr": 3e-3, "weight_decay": 0.0})
    ema, optim = averaged(m, 0.75), optimiser(m, cfg, 2)
    snapshots = []
    for _ in range(2):
        fit(m, [ro], 1, cfg, rng, lambda row: None, float("inf"), optim, ema)
        snapshots.append({k: v.detach().clone().double() for k, v in m.named_parameters()})
    averaged_now = dict(ema.module.named_parameters())
    assert any(not torch.equal(snapshots[0][k], snapshots[1][k]) for k in snapshots[0])
    for k, w1 in snapshots[0].items():
        torch.testing.assert_close(averaged_now[k].double(), 0.75 * w1 + 0.25 * snapshots[1][k], rtol=0, atol=1e-6)
    assert averaged(m, 0.0) is None and not ema.module.training


def _goal_env():
    from eval.envs.miniworld import MiniWorldVLN, load_miniworld

    skip_unless_miniworld_renders()
    env = MiniWorldVLN(image_size=32)
    episode = load_miniworld("train", 1, "goal")[0]
    env.reset(episode)
    return env, episode


@pytest.mark.parametrize("approach", ["field", "object"])
def test_teacher_chunk_is_what_the_teacher_then_does_and_restores_the_agent(approach):
    env, _ = _goal_env()
    teacher = Teacher(env, search=True, stop=0.5, approach=approach)
    for _ in range(3):
        teacher.observe()
        env.step(teacher.action())
    pos, heading, seen = env.position.copy(), env.world.agent.dir, teacher.seen
    chunk = teacher.chunk(4)
    assert np.array_equal(env.position, pos) and env.world.agent.dir == heading and teacher.seen == seen
    steer = teacher.steer  # as the first action left it
    assert teacher.action() == chunk[0] and teacher.steer == steer
    done = []
    for _ in range(len(chunk)):
        teacher.observe()
        done.append(teacher.action())
        env.step(done[-1])
    assert done == chunk and (len(chunk) == 4 or chunk[-1] == 0)


def test_teacher_searches_left_until_the_goal_is_seen_then_stops_inside_its_radius():
    import math

    from eval.envs.miniworld import goal_point

    env, episode = _goal_env()
    teacher = Teacher(env, search=True, stop=0.5)
    lm = teacher.landmark
    assert np.allclose(goal_point(env.expert_grid, env.house, lm), episode.goal)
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


def _face(env, lm, offset_deg: float) -> None:
    """Turn the agent so the landmark's centre lies `offset_deg` to its left."""
    import math

    agent = env.world.agent
    agent.dir = math.atan2(-(lm.z - agent.pos[2]), lm.x - agent.pos[0]) - math.radians(offset_deg)


def test_the_object_teacher_turns_to_the_objects_centre_walks_to_it_and_hands_over_near_the_goal():
    env, _ = _goal_env()
    teacher = Teacher(env, search=True, stop=0.5, approach="object")
    lm = teacher.landmark
    assert env.geodesic(env.position) > 1.0
    for offset, want in [(20.0, 2), (-20.0, 3), (7.0, 1), (-7.0, 1)]:  # a turn is 15 degrees
        _face(env, lm, offset)
        teacher.observe()
        assert teacher.seen and teacher.action() == want, offset
    _face(env, lm, 0.0)
    teacher.observe()
    actions, handed = [], None
    for t in range(200):
        teacher.observe()
        actions.append(teacher.action())
        if handed is None and not teacher.steer:
            handed = t
            assert env.geodesic(env.position) <= 1.0  # handed over near the goal (nothing in the way here)
        if actions[-1] == 0:
            break
        env.step(actions[-1])
    assert actions[-1] == 0 and env.geodesic(env.position) < 0.5 and handed is not None
    assert set(actions[:handed]) <= {1, 2, 3} and actions[:handed].count(1) >= 4


def test_the_object_teacher_hands_over_for_good_when_the_way_to_the_object_is_blocked():
    env, _ = _goal_env()
    teacher = Teacher(env, search=True, stop=0.5, approach="object")
    _face(env, teacher.landmark, 0.0)
    teacher.observe()
    env.world.intersect = lambda *a: True  # everything is in the way
    assert teacher.chunk(4)[0] == env.expert_action(0.5) and not teacher.steer  # the hand-over stands
    assert teacher.action() == env.expert_action(0.5) and not teacher.steer


def test_the_teacher_rejects_an_unknown_approach():
    env, _ = _goal_env()
    with pytest.raises(ValueError, match=r"approach='straight': expected 'field' or 'object'"):
        Teacher(env, search=True, stop=0.5, approach="straight")


def test_patch_change_and_the_oracle_keep_the_goal_patches():
    from pruners import TokenBatch
    from zoo.oracle import OraclePruner, patch_change

    a = np.zeros((16, 16, 3), dtype=np.uint8)
    b = a.copy()
    b[0:4, 4:8] = 10  # patch (0, 1) of a 4 x 4 grid
    b[12:16, 12:16, 0] = 200  # patch (3, 3)
    change = patch_change(a, b, 4)
    assert change[1] == 16 * 10 * 3 and change[15] == 16 * 200 and change.sum() == change[1] + change[15]
    with pytest.raises(ValueError, match="patch grid"):
        patch_change(a, b, 5)
    flat = np.zeros(16)
    oracle = OraclePruner([change, flat, change], keep=3, seed=7)
    oracle.frames = (2, [0, 1])
    feats = torch.randn(1, 3, 16, 4)
    sel = oracle.select(TokenBatch(feats[:, 2], history=feats[:, :2]))
    rand = build_pruner("random", keep=3, seed=7)
    fill = lambda f: rand.select(TokenBatch(feats[:, f])).current[0].tolist()  # noqa: E731
    # the goal's two patches, then the random pruner's first choice among the rest
    first = [i for i in rand.choose(feats[:, 2], None, 16)[0].tolist() if i not in (1, 15)][0]
    assert sel.current.tolist() == [sorted([1, 15, first])]
    assert sel.history[0, 3:].tolist() == [16 + i for i in fill(1)]  # frame 1 changes nowhere: random's own


def test_goal_first_ranks_goal_patches_then_fill_scores():
    change = np.array([0.0, 5.0, 0.0, 9.0, 5.0, 0.0])
    fill = np.array([0.1, 0.0, 0.9, 0.0, 0.0, 0.5])
    assert goal_first(change, 1, fill).tolist() == [3]
    assert goal_first(change, 2, fill).tolist() == [1, 3]  # tie 5 / 5: the lower index
    assert goal_first(change, 4, fill).tolist() == [1, 2, 3, 4]
    assert goal_first(change, 6, fill).tolist() == list(range(6))
    assert goal_first(np.zeros(6), 2, fill).tolist() == [2, 5]  # no goal in view: the fill order
    assert goal_first(np.zeros(6), 2, np.zeros(6)).tolist() == [0, 1]  # all tied: lowest indices


def test_pruned_views_keep_the_budget_and_the_goal():
    rng = np.random.default_rng(0)
    change = np.zeros((10, 64))
    change[:, [5, 40]] = 3.0
    ro = Rollout("go to the red box and stop.", np.zeros((10, 8, 8, 3), np.uint8), [], change)
    never = _plain({"prune_fraction": 0.0, "prune_ratios": [0.9]})
    always = _plain({"prune_fraction": 1.0, "prune_ratios": [0.9]})
    assert pruned_view(ro, 8, 4, 64, 4, never, rng) is None
    assert pruned_view(Rollout("x", ro.frames, []), 8, 4, 64, 4, always, rng) is None  # no goal record
    view = pruned_view(ro, 8, 4, 64, 4, always, rng)  # memory frames 0, 2, 4, 6 and the current one
    assert len(view) == 5 and all(len(v) == 6 and {5, 40} <= set(v.tolist()) for v in view)


def test_a_pruned_training_view_scores_what_the_pruned_agent_computes():
    """The first target position's logits of a pruned view are the agent's own logits on a call that
    keeps the same patches (at their unpruned positions: `keep_positions`)."""
    from zoo.oracle import OraclePruner, frame_indices

    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (5, 112, 112, 3), dtype=np.uint8)
    change = rng.random((5, 64)) + 0.1  # every patch "changes": the view and the oracle rank alike
    ro = Rollout("go to the red box and stop.", frames, [], change)
    cfg = _plain({"prune_fraction": 1.0, "prune_ratios": [0.9]})
    m = StreamVLN.from_preset("zoo_miniworld", seed=4)
    view = pruned_view(ro, 4, m.window_size, 64, m.num_history, cfg, rng)
    oracle = OraclePruner(list(change), ratio=0.9)
    m.set_pruner(oracle)
    m.reset(ro.instruction)
    with frame_indices(m, oracle):
        for f in frames:
            m.act(f)
    assert m.last_call.step == 4 and m.last_call.history == [0, 1, 2, 3]
    assert m.last_call.kept_current == view[-1].tolist()
    with torch.no_grad():
        logits, _ = target_logits(m, [(ro, 4, [1, 0])], [view])
    torch.testing.assert_close(logits[0], m.last_logits[0], rtol=1e-4, atol=1e-4)
    m.keep_positions = False
    with torch.no_grad():
        renumbered, _ = target_logits(m, [(ro, 4, [1, 0])], [view])
    assert not torch.allclose(renumbered[0], logits[0], atol=1e-3)


def _calls_alone(last: list[int]):
    """The zoo preset, three calls of one random rollout with 0, 4 and 2 memory frames (the last one's
    chunk `last`), each call's loss alone and its number of target tokens."""
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (12, 112, 112, 3), dtype=np.uint8)
    ro = Rollout("go to the red box and stop.", frames, [])
    m = StreamVLN.from_preset("zoo_miniworld", seed=2)
    items = [(ro, 0, [2, 2, 2, 2]), (ro, 9, [1, 0]), (ro, 2, last)]
    with torch.no_grad():
        alone = np.array([batch_loss(m, [it]).item() for it in items], dtype=np.float64)
    tokens = np.array([len(target_ids(m, it[2])) for it in items], dtype=np.float64)
    return m, items, alone, tokens


@pytest.mark.slow
def test_a_batch_scores_each_call_as_it_scores_alone():
    """Right padding without a mask: every call's loss in a batch equals its loss alone."""
    m, items, alone, tokens = _calls_alone([3, 1, 1, 1])
    with torch.no_grad():
        together = batch_loss(m, items).item()
    assert together == pytest.approx(np.dot(alone, tokens) / sum(tokens), rel=1e-5)


def test_lm_passes_group_similar_lengths_longest_first():
    seqs = [torch.zeros(n, 2) for n in (100, 50, 480, 500, 260, 90)]
    assert groups(seqs, 2.0) == [[2, 3, 4], [0, 1, 5]]  # by length, each pass in batch order
    assert groups(seqs + [torch.zeros(24, 2)], 2.0) == [[2, 3, 4], [0, 1, 5], [6]]
    assert groups(seqs[:1], 2.0) == [[0]]
    assert groups(seqs) == groups(seqs, split=float("inf")) == [[0, 1, 2, 3, 4, 5]]  # the default: one pass
    with pytest.raises(ValueError, match=r"split must be >= 1 \(inf: one pass\), got 0.5"):
        groups(seqs, split=0.5)


@pytest.mark.slow
def test_a_batch_of_pruned_and_whole_calls_gives_each_calls_logits_in_item_order(monkeypatch):
    """Calls in several LM passes (whole frames and pruned views differ in length) come back item by
    item, each as it scores alone."""
    m, items, _, _ = _calls_alone([3, 1, 1, 1])
    rng = np.random.default_rng(5)
    views = [None, None, [rng.permutation(64)[:6] for _ in range(3)]]
    passes = []
    monkeypatch.setattr(train_zoo, "groups", lambda *a: passes.append(groups(*a)) or passes[-1])
    with torch.no_grad():
        logits, targets = target_logits(m, items, views, split=2.0)
        alone = [target_logits(m, [it], [v]) for it, v in zip(items, views)]
    assert passes[0] == [[1], [0, 2]]  # 4 memory frames whole; none whole and 2 pruned
    torch.testing.assert_close(logits, torch.cat([a[0] for a in alone]), rtol=1e-4, atol=1e-5)
    assert targets.tolist() == torch.cat([a[1] for a in alone]).tolist()


@pytest.mark.slow
def test_the_last_layer_at_the_targets_gives_the_whole_passs_logits_and_gradients():
    """`lm_last_layer=targets` (calls with 3, 4 and 2 target tokens, whole and pruned, in two LM
    passes): the logits and every gradient of the loss as with the last layer over every position."""
    m, items, _, _ = _calls_alone([1])
    rng = np.random.default_rng(5)
    views = [None, None, [rng.permutation(64)[:6] for _ in range(3)]]
    out = {}
    for last_layer in ("all", "targets"):
        m.zero_grad(set_to_none=True)
        logits, targets = target_logits(m, items, views, 2.0, last_layer)
        torch.nn.functional.cross_entropy(logits, targets).backward()
        out[last_layer] = logits.detach(), targets, {n: p.grad for n, p in m.named_parameters() if p.grad is not None}
    (whole, t_all, g_all), (picked, t_picked, g_picked) = out["all"], out["targets"]
    assert whole.shape == (9, m.llm.config.vocab_size) and t_all.tolist() == t_picked.tolist()
    torch.testing.assert_close(picked, whole, rtol=1e-5, atol=1e-5)
    assert g_picked.keys() == g_all.keys() and len(g_all) > 40
    for name, grad in g_all.items():
        torch.testing.assert_close(g_picked[name], grad, rtol=1e-4, atol=1e-6, msg=name)
    with pytest.raises(ValueError, match=r"last_layer must be one of \('all', 'targets'\), got 'first'"):
        target_logits(m, items, views, 2.0, "first")


def test_shares_deal_out_the_batch_by_kept_patches():
    views = [None, [[0, 1], [2]], None, [[5]], [[1, 2, 3]]]
    # costs 3 * 64, 3, 2 * 64, 1, 3: by cost (ties in batch order) 0, 2, 1, 4, 3, dealt out in turn
    assert train_zoo.shares(views, [3, 2, 2, 1, 1], 64, 2) == [[0, 1, 3], [2, 4]]
    assert train_zoo.shares(views, [3, 2, 2, 1, 1], 64, 3) == [[0, 4], [2, 3], [1]]
    assert train_zoo.shares(views[:1], [3], 64, 2) == [[0], []]


def _gradients(m, items, views, **kwargs) -> tuple[float, dict]:
    m.zero_grad(set_to_none=True)
    loss = train_zoo.backward_batch(m, items, views, **kwargs)
    return loss, {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}


@pytest.mark.slow
def test_an_update_shared_out_gives_the_whole_batchs_loss_and_gradients():
    """`update_procs` 2 and 3 (shares of 2 + 1 and 1 + 1 + 1 calls with 3, 4 and 4 target tokens, one
    pruned; STOP tokens weighed 3): the loss and every gradient of the batch computed at once."""
    m, items, _, tokens = _calls_alone([3, 0])
    assert tokens.tolist() == [3.0, 4.0, 4.0]
    rng = np.random.default_rng(6)
    views = [None, None, [rng.permutation(64)[:6] for _ in range(3)]]
    for stop_weight in (1.0, 3.0):
        kw = dict(stop_weight=stop_weight, split=2.0, last_layer="targets")
        whole, g_whole = _gradients(m, items, views, **kw)
        assert len(g_whole) > 40
        for procs in (2, 3):
            loss, g = _gradients(m, items, views, procs=procs, **kw)
            assert loss == pytest.approx(whole, rel=1e-5) and g.keys() == g_whole.keys()
            for name, grad in g_whole.items():
                torch.testing.assert_close(g[name], grad, rtol=1e-4, atol=1e-6, msg=name)
    one, g_one = _gradients(m, items[:1], views[:1])
    loss, g = _gradients(m, items[:1], views[:1], procs=2)  # one item: a share for one process only
    assert loss == pytest.approx(one, rel=1e-5) and g.keys() == g_one.keys()
    with pytest.raises(ValueError, match="procs must be an int >= 1, got 0"):
        train_zoo.backward_batch(m, items, views, procs=0)


@pytest.mark.slow
def test_update_helpers_compute_their_shares_at_the_current_weights():
    """A helper process (one thread) starts from an older copy of the weights: it gets the current
    ones with every share, so its part of the gradient is the one computed here."""
    import copy

    from eval.distributed import spawn_pool

    m, items, _, _ = _calls_alone([3, 0])
    old = copy.deepcopy(m)
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(1.1)
    here, g_here = _gradients(m, items, None, procs=2)
    with spawn_pool(1, train_zoo.helper_start, (old,)) as pool:
        loss, g = _gradients(m, items, None, procs=2, pool=pool)
    assert loss == pytest.approx(here, rel=1e-5) and g.keys() == g_here.keys()
    for name, grad in g_here.items():
        torch.testing.assert_close(g[name], grad, rtol=1e-4, atol=1e-6, msg=name)


def test_without_memory_gradients_only_the_current_frames_features_train_the_tower(monkeypatch):
    """`memory_grad=false` (calls with 0, 4 and 2 memory frames, one pruned): the same loss, and every
    gradient of a reference that encodes all frames at once and detaches the memory frames' features;
    the same shared out to 2 processes. With memory gradients the tower's differ."""
    m, items, _, _ = _calls_alone([3, 0])
    rng = np.random.default_rng(7)
    views = [None, None, [rng.permutation(64)[:6] for _ in range(3)]]
    kw = dict(split=2.0, last_layer="targets")
    with_memory, g_with = _gradients(m, items, views, **kw)
    loss, g = _gradients(m, items, views, memory_grad=False, **kw)
    shared, g_shared = _gradients(m, items, views, memory_grad=False, procs=2, **kw)

    memory = torch.tensor([False] + [True] * 4 + [False] + [True] * 2 + [False])  # the frames in call order
    encode = m.vision.encode
    monkeypatch.setattr(
        m.vision,
        "encode",
        lambda px: (lambda f: (torch.where(memory[:, None, None], f.detach(), f), None))(encode(px)[0]),
    )
    ref, g_ref = _gradients(m, items, views, **kw)
    assert loss == pytest.approx(ref, rel=1e-5) and with_memory == pytest.approx(ref, rel=1e-5)
    assert shared == pytest.approx(ref, rel=1e-5)
    assert g.keys() == g_ref.keys() == g_shared.keys() == g_with.keys() and len(g_ref) > 40
    for name, grad in g_ref.items():
        torch.testing.assert_close(g[name], grad, rtol=1e-4, atol=1e-6, msg=name)
        torch.testing.assert_close(g_shared[name], grad, rtol=1e-4, atol=1e-6, msg=name)
    tower = [n for n in g_ref if n.startswith("vision.")]
    assert tower and all(not torch.allclose(g_with[n], g_ref[n], rtol=1e-3, atol=1e-7) for n in tower[:4])


def test_stop_weight_weighs_the_tokens_of_chunks_that_end_in_stop():
    m, items, alone, tokens = _calls_alone([0])
    with torch.no_grad():
        weighted = batch_loss(m, items, stop_weight=3.0).item()
    w = tokens * np.array([1.0, 3.0, 3.0])
    assert weighted == pytest.approx(np.dot(alone, w) / w.sum(), rel=1e-5)
    assert weighted != pytest.approx(np.dot(alone, tokens) / tokens.sum(), rel=1e-3)
    with pytest.raises(ValueError, match="stop_weight must be > 0, got 0.0"):
        batch_loss(m, items, stop_weight=0.0)


def _plain(settings: dict):
    """conf/train_zoo.yaml with `settings` over it and without its speed-ups and pruned views: updates in one
    process, one padded LM pass with the last layer everywhere, whole frames."""
    plain = {"update_procs": 1, "lm_split": float("inf"), "lm_last_layer": "all", "prune_fraction": 0.0}
    return OmegaConf.merge(_recipe_file(), {**plain, "rollout_views": 0.0}, settings)


def _recipe_file():
    """conf/train_zoo.yaml without Hydra's keys, which Hydra takes out of the config it composes."""
    cfg = OmegaConf.load("conf/train_zoo.yaml")
    del cfg["hydra"], cfg["defaults"]
    cfg.logger = OmegaConf.merge(OmegaConf.load("conf/logger/wandb.yaml"), cfg.logger)
    cfg.env = OmegaConf.load("conf/env/miniworld.yaml")
    return cfg


def _short_run_config(**settings):
    """conf/train_zoo.yaml shrunk to a run of seconds: behaviour cloning and one DAgger round, updates in
    this process (`update_procs: 1`; starting the shipped recipe's 2 update processes takes ~7 s a run)."""
    _goal_env()  # skips without MiniWorld rendering
    cfg = _recipe_file()
    cfg.merge_with(
        {
            "stages": [{"style": "goal", "episodes": 3}],
            "bc_epochs": 0.1,
            "dagger_rounds": 1,
            "dagger_steps": 1,
            "dagger_episodes": 2,
            "eval_episodes": 1,
            "eval_skip": 0,
            "max_steps": 6,
            "batch_size": 4,
            "threads": 1,
            "workers": 1,
            "update_procs": 1,
            "logger": {"name": "none"},
            **settings,
        }
    )
    return cfg


def test_the_composed_trainer_config_logs_to_stdout_only_and_is_the_file_without_hydras_keys():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="train_zoo", return_hydra_config=True)
    assert list(cfg.hydra.job_logging.handlers) == ["console"]  # no train_zoo.log in `out`
    task = OmegaConf.to_container(cfg)
    del task["hydra"]
    assert task == OmegaConf.to_container(_recipe_file())  # what `_short_run_config` starts from


@pytest.mark.slow
def test_a_short_run_rewrites_its_checkpoint_after_every_check(tmp_path):
    from zoo.trainer import train

    cfg = _short_run_config(update_procs=2)  # the shipped recipe's settings: pruned views, 2 update processes
    report = train(cfg, tmp_path)
    saved = json.loads((tmp_path / "train.json").read_text())
    assert [len(s["eval"]) for s in saved["stages"]] == [2] and saved["stages"] == report["stages"]
    assert saved["config"]["dagger_steps"] == 1
    ran = [r["updates"] for r in saved["stages"][0]["eval"]]  # the updates run before each check
    assert ran[0] >= 1 and ran[1] == 1
    phases = saved["phase_minutes"]  # where the run's time went
    assert list(phases) == ["rollouts", "updates", "checks"] and all(v > 0 for v in phases.values())
    assert sum(phases.values()) <= saved["minutes"]
    model = StreamVLN.from_pretrained(str(tmp_path), dtype="float32")
    assert (model.grid, model.window_size, model.num_history, model.vision.window) == (12, 4, 1, 1)
    assert (model.vision.config.num_hidden_layers, model.vision.config.hidden_size) == (2, 128)
    assert model.keep_positions is True
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg.merge_with({"init": str(tmp_path), "lr": 0.0})  # fine-tune at learning rate 0: the same weights
    train(cfg, tmp_path / "again")
    again = StreamVLN.from_pretrained(str(tmp_path / "again"), dtype="float32")
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in before.items())  # starts from the checkpoint


@pytest.mark.slow
@pytest.mark.parametrize("keep", ["best", "last"])
def test_keep_best_saves_the_best_held_out_rounds_weights(tmp_path, monkeypatch, keep):
    import zoo.trainer as tz

    scores = iter([50.0, 40.0])
    saved = []
    monkeypatch.setattr(tz, "evaluate", lambda *a: {"success": next(scores), "spl": 0.0})
    monkeypatch.setattr(
        tz.StreamVLN,
        "save_pretrained",
        lambda model, out, **kw: saved.append({k: v.clone() for k, v in model.state_dict().items()}),
    )
    cfg = _short_run_config(keep=keep)
    report = tz.train(cfg, tmp_path)
    stage = json.loads((tmp_path / "train.json").read_text())["stages"][0]
    assert [r["success"] for r in stage["eval"]] == [50.0, 40.0] and stage == report["stages"][0]
    assert stage["kept_round"] == (0 if keep == "best" else 1) and len(saved) == (1 if keep == "best" else 2)
    if keep == "last":  # the DAgger round trained: its weights differ from behaviour cloning's
        assert any(not torch.equal(v, saved[0][k]) for k, v in saved[1].items())


@pytest.mark.slow
def test_rollouts_and_checks_in_worker_processes_equal_those_in_process():
    from eval.envs.miniworld import load_miniworld
    from zoo.trainer import Workers, evaluate, rollout_seed

    env, _ = _goal_env()
    episodes = load_miniworld("train", 3, "goal")
    cfg = _plain({"max_steps": 8, "chunk": 4, "teacher_stop": 0.5, "prune_fraction": 0.5})
    env.max_steps = 8
    model = StreamVLN.from_preset("zoo_miniworld", seed=0)
    tasks = [("rollout", e, 0.5, rollout_seed(0, 0, 1, i), True, model.grid) for i, e in enumerate(episodes)]
    with pytest.raises(ValueError, match="workers must be >= 1, got 0"):
        Workers(0, env, cfg, 1)
    here, there = Workers(1, env, cfg, 1).map(model, tasks), Workers(2, env, cfg, 1).map(model, tasks)
    for a, b in zip(here, there, strict=True):
        assert a.instruction == b.instruction and a.calls == b.calls
        assert np.array_equal(a.frames, b.frames) and np.array_equal(a.goal_change, b.goal_change)
    assert evaluate(model, Workers(1, env, cfg, 1), episodes) == evaluate(model, Workers(2, env, cfg, 1), episodes)


def test_a_rollout_on_views_acts_on_the_goal_patches_and_restores_the_pruner():
    from eval.envs.miniworld import load_miniworld
    from zoo.trainer import rollout

    env, _ = _goal_env()
    env.max_steps = 1  # one call, on a first frame that shows the goal (2 patches of 64)
    episode = load_miniworld("train", 3, "goal")[2]
    keys = {"max_steps": 1, "chunk": 4, "teacher_stop": 0.5, "prune_fraction": 0.0, "prune_ratios": [0.9]}
    model = StreamVLN.from_preset("zoo_miniworld", seed=0)
    unpruned = model.pruner
    plain = rollout(env, episode, model, 0.5, np.random.default_rng(0), _plain(keys), True)
    assert plain.view is None and plain.goal_change is None
    cfg = _plain({**keys, "rollout_views": 1.0})
    ro = rollout(env, episode, model, 0.5, np.random.default_rng(0), cfg, True)
    assert ro.view == 0.9 and model.pruner is unpruned and "visual_tokens" not in vars(model)
    goal = set(np.flatnonzero(ro.goal_change[0]).tolist())
    assert model.last_call.step == 0 and len(goal) == 2
    assert len(model.last_call.kept_current) == 6 and goal <= set(model.last_call.kept_current)


def test_dagger_rollouts_stop_within_dagger_stop_and_expert_rollouts_within_teacher_stop():
    from eval.envs.miniworld import load_miniworld
    from zoo.trainer import rollout

    env, _ = _goal_env()
    episode = load_miniworld("train", 1, "goal")[0]
    keys = {"max_steps": 80, "chunk": 4, "teacher_stop": 0.25, "prune_fraction": 0.0}
    expert = rollout(env, episode, None, 1.0, np.random.default_rng(0), _plain(keys), True)
    expert_end = env.geodesic(env.position)
    model = StreamVLN.from_preset("zoo_miniworld", seed=0)
    cfg = _plain({**keys, "dagger_stop": 0.75})
    dagger = rollout(env, episode, model, 1.0, np.random.default_rng(0), cfg, True)  # beta 1: the teacher drives
    dagger_end = env.geodesic(env.position)
    n = len(dagger.calls)
    assert expert.calls[-1][1] == [0] and dagger.calls[-1][1] == [0] and n < len(expert.calls)
    assert [c[0] for _, c in dagger.calls[:-1]] == [c[0] for _, c in expert.calls[: n - 1]]
    assert expert_end <= 0.25 < dagger_end <= 0.75


def test_stop_distances_must_lie_inside_the_success_radius():
    from zoo.trainer import stage_config

    cfg = OmegaConf.create({"success_distance": 1.0, "max_steps": 120, "teacher_stop": 0.5, "dagger_stop": None})
    assert stage_config(cfg, OmegaConf.create({"style": "goal", "episodes": 5})).dagger_stop is None
    for key, value in (("teacher_stop", 1.0), ("dagger_stop", 0.0), ("dagger_stop", 1.5)):
        with pytest.raises(ValueError, match=rf"{key} must be in \(0, success_distance=1.0\), got {value}"):
            stage_config(OmegaConf.merge(cfg, {key: value}), OmegaConf.create({"style": "goal", "episodes": 5}))
    r2r = OmegaConf.create({"style": "r2r", "episodes": 5, "success_distance": 3.0})
    assert stage_config(OmegaConf.merge(cfg, {"dagger_stop": 1.5}), r2r).dagger_stop == 1.5


@pytest.mark.slow
def test_the_sanity_check_gives_the_same_means_in_worker_processes(tmp_path):
    from zoo.sanity import sanity

    _goal_env()
    StreamVLN.from_preset("zoo_miniworld", seed=0).save_pretrained(tmp_path, tower="stprune/siglip-zoo_miniworld")
    args = (str(tmp_path), "goal", 3, 0.9, 1.0, 5)
    with pytest.raises(ValueError, match="modes must be a non-empty subset of full, blind, random, oracle"):
        sanity(*args, modes=("full", "best"))
    alone = sanity(*args, modes=("blind", "oracle"))
    assert list(alone) == ["blind", "oracle"] and alone["blind"]["episodes"] == 3
    # 5 steps of 0.25 m cannot close a 3-6 m start to 1 m: every episode fails, so the mean and its error are 0
    assert (alone["blind"]["success"], alone["blind"]["stderr"]["success"]) == (0.0, 0.0)
    assert "gap_vs_random" not in alone["oracle"]
    assert sanity(*args, modes=("blind", "oracle"), workers=2) == alone


def test_the_action_table_buckets_steps_by_goal_patches_and_counts_teacher_by_agent():
    from zoo.sanity import action_table

    steps = [(0, 2, 2), (0, 1, 2), (2, 1, 1), (4, 3, 1), (4, 3, 3), (4, 0, 0), (9, 1, 1)]
    table = action_table(steps)
    assert list(table) == ["0", "1-2", "3-5", "6+"]
    assert [t["steps"] for t in table.values()] == [2, 1, 3, 1]
    assert table["0"]["confusion"][2][2] == 1 and table["0"]["confusion"][1][2] == 1
    assert table["0"]["agreement"] == 0.5 and table["3-5"]["agreement"] == pytest.approx(2 / 3)
    assert table["3-5"]["confusion"][3] == [0, 1, 0, 1] and table["6+"]["confusion"][1][1] == 1
    assert np.isnan(action_table([])["0"]["agreement"])


def test_the_sanity_check_logs_one_teacher_label_per_executed_step(tmp_path):
    from zoo.sanity import sanity

    _goal_env()
    StreamVLN.from_preset("zoo_miniworld", seed=0).save_pretrained(tmp_path, tower="stprune/siglip-zoo_miniworld")
    res = sanity(str(tmp_path), "goal", 2, 0.9, 1.0, 4, modes=("full", "oracle"), actions=True)
    for mode in ("full", "oracle"):
        table = res[mode]["actions"]
        total = sum(t["steps"] for t in table.values())
        assert total == round(res[mode]["steps_taken"] * 2) > 0
        teacher = np.sum([t["confusion"] for t in table.values()], axis=0).sum(1)  # (4,) teacher's actions
        assert teacher[2] > 0  # the search teacher turns left before it has seen the goal
    assert "actions" not in sanity(str(tmp_path), "goal", 2, 0.9, 1.0, 4, modes=("full",))["full"]


def test_the_paired_gap_is_the_mean_difference_with_its_own_error():
    from zoo.sanity import paired_gap

    a = [{"success": v} for v in (1, 1, 0, 1)]
    b = [{"success": v} for v in (0, 1, 0, 0)]
    diff = np.array([100.0, 0.0, 0.0, 100.0])
    assert paired_gap(a, b) == pytest.approx((50.0, diff.std(ddof=1) / 2))
    assert paired_gap(a, a) == (0.0, 0.0)  # identical outcomes: no uncertainty about the gap
    assert np.isnan(paired_gap(a[:1], b[:1])[1])
    with pytest.raises(ValueError, match="equally many"):
        paired_gap(a, b[:2])


@pytest.mark.slow
def test_goal_removed_takes_out_the_goal_landmark_even_when_another_object_is_nearer_the_goal_point():
    from eval.envs.miniworld import load_miniworld
    from zoo.oracle import GoalRemoved, goal_landmark

    env, _ = _goal_env()
    env.reset(load_miniworld("val_unseen", 91, "goal")[90])  # another object stands nearer its goal point
    world, goal, lm = env.world, env.goal, goal_landmark(env)
    objects = [e for e in world.entities if e is not world.agent and getattr(e, "radius", 0) > 0]
    nearest = min(objects, key=lambda e: float(np.hypot(e.pos[0] - goal[0], e.pos[2] - goal[2])))
    assert np.hypot(nearest.pos[0] - lm.x, nearest.pos[2] - lm.z) > 1.0
    rendered, before = [], list(world.entities)
    world.render_obs = lambda: rendered.append(list(world.entities)) or np.zeros((1, 1, 3), np.uint8)
    remover = GoalRemoved(env)
    remover()
    (gone,) = [e for e in before if e not in rendered[0]]
    assert np.hypot(gone.pos[0] - lm.x, gone.pos[2] - lm.z) < 1e-6 and world.entities == before
    env.reset(load_miniworld("val_unseen", 1, "goal")[0])  # the next episode: its own goal object
    assert remover.landmark() is not lm and remover.landmark() == goal_landmark(env)


@pytest.mark.parametrize("kind", ["key", "medkit"])  # a coloured object and a mesh one
def test_goal_removed_renders_the_frame_without_the_goal_object(kind):
    from eval.envs.miniworld import load_miniworld
    from zoo.oracle import GoalRemoved, goal_landmark, patch_change

    env, _ = _goal_env()
    for episode in load_miniworld("val_unseen", 30, "goal"):
        env.reset(episode)
        if goal_landmark(env).kind == kind:
            break
    lm, agent = goal_landmark(env), env.world.agent
    centre = np.array([lm.x, 0.0, lm.z])
    away = (env.goal - centre) / np.linalg.norm(env.goal - centre)  # towards its goal point
    agent.pos = centre + 2.0 * away  # 2 m from the object, facing it
    agent.dir = np.arctan2(away[2], -away[0])  # MiniWorld: dir_vec = (cos d, 0, -sin d) = -away
    change = patch_change(env.observe(), GoalRemoved(env)(), 4)
    assert goal_landmark(env).kind == kind and change.sum() > 0
    assert change[:8].sum() == 0  # the object stands on the floor: the upper half of the frame is unchanged


def test_a_stage_sets_its_own_success_radius_and_step_limit():
    from zoo.trainer import stage_config

    cfg = OmegaConf.create({"success_distance": 1.0, "max_steps": 120, "lr": 1e-3})
    r2r = stage_config(
        cfg, OmegaConf.create({"style": "r2r", "episodes": 5, "success_distance": 3.0, "max_steps": 250})
    )
    goal = stage_config(cfg, OmegaConf.create({"style": "goal", "episodes": 5}))
    assert (r2r.success_distance, r2r.max_steps, r2r.lr) == (3.0, 250, 1e-3)
    assert (goal.success_distance, goal.max_steps) == (1.0, 120) and cfg.max_steps == 120
    with pytest.raises(ValueError, match="valid keys: style, episodes, success_distance, max_steps, bc_epochs"):
        stage_config(cfg, OmegaConf.create({"style": "r2r", "episodes": 5, "radius": 3.0}))
    with pytest.raises(ValueError, match="success_distance must be > 0 .* got -1.0, 120"):
        stage_config(cfg, OmegaConf.create({"style": "r2r", "episodes": 5, "success_distance": -1.0}))


def test_a_stage_sets_its_own_training_sizes():
    from zoo.trainer import stage_config

    sizes = {"bc_epochs": 2, "dagger_rounds": 4, "dagger_episodes": 300, "dagger_steps": 1000}
    cfg = OmegaConf.create({"success_distance": 1.0, "max_steps": 120, **sizes})
    own = {"bc_epochs": 0.5, "dagger_rounds": 0, "dagger_episodes": 100, "dagger_steps": 500}
    stage = stage_config(cfg, OmegaConf.create({"style": "r2r", "episodes": 5, **own}))
    assert {k: stage[k] for k in sizes} == own and {k: cfg[k] for k in sizes} == sizes
    with pytest.raises(ValueError, match="stage goal: dagger_rounds must be >= 0, got -1"):
        stage_config(cfg, OmegaConf.create({"style": "goal", "episodes": 5, "dagger_rounds": -1}))


@pytest.mark.slow
@pytest.mark.parametrize("replay", [False, True])
def test_a_curriculum_goes_on_from_the_kept_round_with_each_stages_settings(tmp_path, monkeypatch, replay):
    """Goal episodes, then R2R-like ones at their own radius and step limit; with `keep: best` the
    second stage starts from the first stage's best held-out round, not its last; with `replay` it
    also trains on the first stage's rollouts."""
    import zoo.trainer as tz

    scores = iter([50.0, 40.0, 10.0, 20.0])  # stage 1 keeps round 0
    radii, starts, ends, datas, real_fit = [], [], [], [], tz.fit
    monkeypatch.setattr(
        tz, "evaluate", lambda model, workers, eps: radii.append(workers.spec) or {"success": next(scores), "spl": 0.0}
    )

    def fit(model, *args, **kwargs):
        starts.append({k: v.clone() for k, v in model.state_dict().items()})
        datas.append(list(args[0]))
        ran = real_fit(model, *args, **kwargs)
        ends.append({k: v.clone() for k, v in model.state_dict().items()})
        return ran

    monkeypatch.setattr(tz, "fit", fit)
    r2r = {"style": "r2r", "episodes": 2, "success_distance": 3.0, "max_steps": 8}
    cfg = _short_run_config(keep="best", replay=replay, stages=[{"style": "goal", "episodes": 2}, r2r])
    report = tz.train(cfg, tmp_path)
    assert [s["style"] for s in report["stages"]] == ["goal", "r2r"]
    assert [s["kept_round"] for s in report["stages"]] == [0, 1]
    assert [(s["success_distance"], s["max_steps"]) for s in radii] == [(1.0, 6)] * 2 + [(3.0, 8)] * 2
    round0 = starts[1]  # stage 1's DAgger round starts from its behaviour-cloned (round 0) weights
    assert any(not torch.equal(v, round0[k]) for k, v in ends[1].items())  # and changes them
    assert all(torch.equal(v, round0[k]) for k, v in starts[2].items())  # stage 2 starts from round 0
    goal_rollouts, stage2 = datas[1], datas[2]  # stage 1's expert + DAgger rollouts; stage 2's BC data
    assert len(goal_rollouts) == 4 and len(stage2) == (6 if replay else 2)
    assert all(a is b for a, b in zip(stage2, goal_rollouts)) == replay


@pytest.mark.slow
def test_with_ema_the_averaged_weights_act_are_checked_and_saved(tmp_path, monkeypatch):
    import zoo.trainer as tz

    checked, ends, real_fit = [], [], tz.fit
    monkeypatch.setattr(
        tz,
        "evaluate",
        lambda model, workers, eps: (
            checked.append({k: v.clone() for k, v in model.state_dict().items()})
            or {"success": 10.0 * len(checked), "spl": 0.0}
        ),
    )

    def fit(model, *args, **kwargs):
        ran = real_fit(model, *args, **kwargs)
        ends.append({k: v.clone() for k, v in model.state_dict().items()})
        return ran

    monkeypatch.setattr(tz, "fit", fit)
    tz.train(_short_run_config(keep="last", ema=0.5, bc_epochs=0.5, dagger_steps=3), tmp_path)
    saved = tz.StreamVLN.from_pretrained(str(tmp_path), dtype="float32").state_dict()
    assert len(checked) == 2 and all(torch.equal(saved[k], v) for k, v in checked[-1].items())
    assert any(not torch.equal(saved[k], v) for k, v in ends[-1].items())  # not the trained weights
    with pytest.raises(ValueError, match=r"ema must be in \[0, 1\) \(0: off\), got 1.0"):
        tz.train(_short_run_config(ema=1.0), tmp_path)
    with pytest.raises(ValueError, match=r"update_procs must be an int >= 1, got 0"):
        tz.train(_short_run_config(update_procs=0), tmp_path)
    with pytest.raises(ValueError, match=r"update_procs > 1 shares updates out to CPU processes; got device='cuda'"):
        tz.train(_short_run_config(update_procs=2, device="cuda"), tmp_path)
    with pytest.raises(ValueError, match="memory_grad must be true or false, got 'no'"):
        tz.train(_short_run_config(memory_grad="no"), tmp_path)


@pytest.mark.slow
def test_a_stage_without_updates_only_collects_rollouts_for_the_next(tmp_path, monkeypatch):
    """`bc_epochs: 0, dagger_rounds: 0`: the stage checks the model it was given and keeps it
    unchanged; with `replay` the next stage trains on that stage's expert rollouts too."""
    import zoo.trainer as tz

    scores, datas, real_fit = iter([30.0, 10.0, 20.0]), [], tz.fit
    monkeypatch.setattr(tz, "evaluate", lambda model, workers, eps: {"success": next(scores), "spl": 0.0})

    def fit(model, *args, **kwargs):
        datas.append(list(args[0]))
        return real_fit(model, *args, **kwargs)

    monkeypatch.setattr(tz, "fit", fit)
    first = {"style": "goal", "episodes": 3, "bc_epochs": 0, "dagger_rounds": 0}
    r2r = {"style": "r2r", "episodes": 2, "success_distance": 3.0, "max_steps": 8}
    cfg = _short_run_config(keep="best", replay=True, stages=[first, r2r])
    start = {
        k: v.clone() for k, v in tz.StreamVLN.from_preset(cfg.preset, seed=cfg.seed, vision={}).state_dict().items()
    }
    report = tz.train(cfg, tmp_path)
    goal, second = report["stages"]
    assert (len(goal["eval"]), goal["kept_round"], goal["samples"]) == (1, 0, sum(len(r.calls) for r in datas[0][:3]))
    assert len(datas) == 2 and len(datas[0]) == 5  # stage 2: BC on 3 goal + 2 r2r expert rollouts, then a round
    assert [r.instruction for r in datas[0][:3]] == [e.instruction for e in tz.load_miniworld("train", 3, "goal")]
    assert second["kept_round"] == 1 and len(second["eval"]) == 2
    saved = tz.StreamVLN.from_pretrained(str(tmp_path), dtype="float32").state_dict()
    assert any(not torch.equal(saved[k], v) for k, v in start.items())


@pytest.mark.slow
def test_an_interrupted_run_resumes_from_its_last_check_to_the_same_weights(tmp_path, monkeypatch):
    """Killed during stage 2's first DAgger round, then `resume: true`: stage 1's rollouts (for `replay`)
    and stage 2's are collected again, and the run ends as the uninterrupted one did."""
    import zoo.trainer as tz

    r2r = {"style": "r2r", "episodes": 2, "success_distance": 3.0, "max_steps": 8}
    settings = dict(ema=0.5, replay=True, keep="last", dagger_rounds=2, dagger_steps=2)
    cfg = _short_run_config(stages=[{"style": "goal", "episodes": 2}, r2r], **settings)
    whole = tz.train(cfg, tmp_path / "whole")
    weights = tz.StreamVLN.from_pretrained(str(tmp_path / "whole"), dtype="float32").state_dict()
    assert not (tmp_path / "whole" / "resume.pt").exists()

    real_evaluate, calls = tz.evaluate, []

    def killed(*args):
        calls.append(1)
        if len(calls) == 5:  # stage 2, round 1: after its rollouts and updates
            raise KeyboardInterrupt
        return real_evaluate(*args)

    monkeypatch.setattr(tz, "evaluate", killed)
    with pytest.raises(KeyboardInterrupt):
        tz.train(cfg, tmp_path / "cut")
    monkeypatch.setattr(tz, "evaluate", real_evaluate)
    saved = torch.load(tmp_path / "cut" / "resume.pt", weights_only=True)
    assert (saved["stage"], saved["round"]) == (1, 0)
    cfg.merge_with({"resume": True, "max_minutes": 60})
    report = tz.train(cfg, tmp_path / "cut")
    again = tz.StreamVLN.from_pretrained(str(tmp_path / "cut"), dtype="float32").state_dict()
    assert all(torch.equal(v, again[k]) for k, v in weights.items())
    assert report["stages"] == whole["stages"] and [(r["stage"], r["round"]) for r in report["resumed"]] == [(1, 0)]
    assert not (tmp_path / "cut" / "resume.pt").exists()
    with pytest.raises(ValueError, match=r"resume=true, but .*resume.pt does not exist"):
        tz.train(cfg, tmp_path / "cut")


def test_resuming_with_other_settings_names_them(tmp_path):
    import zoo.trainer as tz

    cfg = _short_run_config(dagger_rounds=0)
    torch.save({"config": OmegaConf.to_container(cfg)}, tmp_path / "resume.pt")
    cfg.merge_with({"resume": True, "lr": 5e-4, "workers": 2})
    with pytest.raises(ValueError, match=r"resume=true: lr=0.0005 \(saved 0.001\) differ from the run saved in"):
        tz.train(cfg, tmp_path)

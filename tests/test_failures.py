"""eval.analysis.failures (tools/failures.py): episode outcomes from hand-placed objects and from replayed
MiniWorld runs."""

import json

import numpy as np
import pytest
import yaml
from rendering import skip_unless_miniworld_renders
from scripts import run_script

from eval.analysis.failures import OUTCOMES, outcome, surface_distance
from eval.envs.miniworld import Landmark

GOAL = Landmark("ball", "red", 0.0, 0.0, 0, 0.0)  # radius 0.43
OTHER = Landmark("box", "blue", 4.0, 0.0, 0, 0.0)  # radius 0.57


def rec(success=0.0, reached=0.0, actions=(1, 0)):
    return {"success": success, "oracle_success": reached, "actions": list(actions)}


@pytest.mark.parametrize(
    "record, x, expected",
    [
        (rec(success=1.0, reached=1.0), 1.5, "success"),
        (rec(), 3.0, "other_object"),  # 2.57 m from the goal's surface, 0.43 m from the box's
        (rec(reached=1.0), 3.0, "other_object"),
        (rec(), 2.0, "stopped_short"),  # 1.57 m from the goal, 1.43 from the box: not within 1 m
        (rec(reached=1.0), -2.0, "stopped_after_reaching"),  # 1.57 m from the goal, 5.43 m from the box
        (rec(actions=(1, 1)), 3.0, "searching"),  # no STOP: the step limit
        (rec(reached=1.0, actions=(1, 1)), 3.0, "walked_past"),
        (rec(actions=()), 3.0, "searching"),
    ],
)
def test_outcome_is_the_first_that_applies(record, x, expected):
    near = 2.0 if expected != "stopped_short" else 1.0
    assert outcome(record, np.array([x, 0.0, 0.0]), GOAL, [GOAL, OTHER], near) == expected


def test_other_object_needs_another_object_nearer_than_the_goal():
    assert outcome(rec(), np.array([2.0, 0.0, 0.0]), GOAL, [GOAL, OTHER], 5.0) == "other_object"  # 1.57 vs 1.43
    assert outcome(rec(), np.array([1.7, 0.0, 0.0]), GOAL, [GOAL, OTHER], 5.0) == "stopped_short"  # 1.27 vs 1.73
    assert outcome(rec(), np.array([3.0, 0.0, 0.0]), GOAL, [GOAL], 5.0) == "stopped_short"  # no other object
    assert surface_distance(OTHER, 4.2, 0.0) == 0.0 and surface_distance(GOAL, 0.0, 3.0) == pytest.approx(2.57)
    with pytest.raises(ValueError, match="near must be > 0 m, got 0"):
        outcome(rec(), np.zeros(3), GOAL, [GOAL], 0)


@pytest.mark.parametrize("actions", [[1, 2, 1, 1, 3, 1, 0, 1, 1], [1, 1, 2] * 10, [], [0, 1]])
def test_replay_moves_as_step_does_up_to_stop_and_the_step_limit(actions):
    from eval.datasets import load_dataset
    from eval.envs.kinematic import KinematicEnv
    from tests.test_run import config

    episode = load_dataset(config().dataset)[0]
    env = KinematicEnv(max_steps=12, image_size=8)
    env.reset(episode)
    for a in actions:
        if env.done:
            break
        env.step(a)
    stepped = env.position.copy()
    final = env.replay(episode, actions)
    np.testing.assert_array_equal(final, stepped)
    assert not np.array_equal(final, episode.start_position) or actions[:1] in ([], [0])
    with pytest.raises(ValueError, match="actions must be 0 .* got 4"):
        env.replay(episode, [1, 4])


class Scripted:
    """An agent that plays fixed actions."""

    def __init__(self, actions):
        self.actions = list(actions)

    def reset(self, instruction):
        self.queue = list(self.actions)
        self.last_call = None

    def act(self, obs):
        return self.queue.pop(0) if self.queue else 0

    def end_episode(self):
        return {}


@pytest.mark.slow
def test_replayed_and_recorded_final_positions_give_the_same_outcomes(tmp_path, capsys):
    from eval.envs.miniworld import MiniWorldVLN, load_miniworld
    from eval.loop import run_episode

    skip_unless_miniworld_renders()
    env = MiniWorldVLN(image_size=32, success_distance=1.0, max_steps=40)
    episodes = load_miniworld("val_unseen", 3, "goal")
    scripts = [episodes[0].gt_actions, [2] * 3 + [1] * 8 + [0], [3] * 50]  # the expert; a walk; the step limit
    records = [run_episode(Scripted(a), env, e) for a, e in zip(scripts, episodes)]
    cfg = {
        "pruner": {"name": "ours"},
        "ratio": 0.9,
        "dataset": {"name": "miniworld_goal", "split": "val_unseen", "count": 3, "style": "goal"},
        "env": {"name": "miniworld", "max_steps": 40, "image_size": None, "success_distance": 1.0},
    }
    for name, keep in (("ours_r0.9", True), ("ours_r0.8", False)):
        folder = tmp_path / "runs" / name
        folder.mkdir(parents=True)
        (folder / "config.yaml").write_text(yaml.safe_dump({**cfg, "ratio": float(name[-3:])}))
        lines = [json.dumps({k: v for k, v in r.items() if keep or k != "final_position"}) for r in records]
        (folder / "episodes.jsonl").write_text("\n".join(lines) + "\n" + ('{"episode_id": "x' if keep else ""))
    run_script(
        "failures", [str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--workers", "2"]
    )  # one folder each
    captured = capsys.readouterr()
    assert captured.err.count("skipping a truncated last line") == 1  # ours_r0.9's, read once
    out = captured.out.splitlines()  # (MiniWorld may print first)
    table = out[next(i for i, line in enumerate(out) if line.startswith("| method |")) :]
    assert table[2].split("|")[4:] == table[3].split("|")[4:]  # the same shares at both "ratios"
    rows = list(csv_rows(tmp_path / "out" / "failures.csv"))
    found = {r["outcome"]: int(r["episodes"]) for r in rows if r["ratio"] == "0.9"}
    assert sum(found.values()) == 3 and set(found) == set(OUTCOMES)
    assert found["success"] == 1 and found["searching"] + found["walked_past"] == 1
    assert (tmp_path / "out" / "failures.md").read_text().startswith("| method | ratio | episodes | success |")


def csv_rows(path):
    import csv

    with open(path) as f:
        yield from csv.DictReader(f)

"""eval.analysis.coverage (tools/goal_coverage.py): the share of the goal object's patches a pruner keeps."""

from pathlib import Path

import numpy as np
import pytest
from rendering import skip_unless_miniworld_renders
from scripts import run_script

from eval.analysis.coverage import coverage, goal_frames, kept_current, share_kept
from models.streamvln import StreamVLN
from pruners import build_pruner
from zoo.oracle import OraclePruner, patch_change

ZOO = Path(__file__).resolve().parents[1] / "zoo" / "streamvln_zoo_miniworld"


def test_share_kept_counts_the_goal_patches_among_the_kept_ones():
    assert share_kept(np.array([1, 2, 3]), np.array([2, 3, 9])) == pytest.approx(2 / 3)
    assert share_kept(np.array([0]), np.array([5])) == 0.0
    with pytest.raises(ValueError, match="goal must hold at least one patch index"):
        share_kept(np.array([1]), np.array([], dtype=int))


@pytest.fixture(scope="module")
def scene():
    skip_unless_miniworld_renders()
    from eval.envs.miniworld import MiniWorldVLN, load_miniworld

    model = StreamVLN.from_pretrained(str(ZOO), dtype="float32")
    env = MiniWorldVLN(image_size=168, success_distance=1.0, max_steps=120)
    episodes = load_miniworld("val_unseen", 12, "goal")
    actions = {episodes[4].episode_id: [3, 2, 1, 1, 0, 1]}  # right, left (back to the start pose), 2 x ahead, STOP
    return model, env, episodes, goal_frames(env, episodes, model.grid, actions, every=2)


def test_frames_are_the_start_frames_and_every_nth_path_frame_that_show_the_goal(scene):
    model, _, _, frames = scene
    assert [kind for kind, _, _ in frames] == ["start", "path", "path", "start"]  # episodes 4 and 11 show it
    (_, start, goal), (_, back, goal_back) = frames[:2]  # after step 2: the start pose again
    assert np.array_equal(back, start) and np.array_equal(goal_back, goal) and goal.size == 4
    assert not np.array_equal(frames[2][1], start)  # after step 4, two steps ahead; the STOP ends the path
    for _, frame, goal in frames:
        assert frame.shape == (168, 168, 3) and goal.size and goal.max() < model.grid**2


def test_the_oracle_keeps_every_goal_patch_random_fewer_and_unpruned_all(scene):
    model, _, _, frames = scene
    start = [f for f in frames if f[0] == "start"]
    everything = coverage(model, build_pruner("random", ratio=0.0), start)["start"]
    assert (everything["share"], everything["any"], everything["frames"]) == (100.0, 100.0, len(start))
    oracle = OraclePruner([], ratio=0.9)
    model.set_pruner(oracle)
    for _, frame, goal in start:
        oracle.changes[:] = [patch_change(frame, frame, model.grid)]  # no goal patches: the random fill
        oracle.changes[0][goal] = 1.0
        kept = kept_current(model, frame)
        assert len(kept) == 14 and share_kept(kept, goal) == (1.0 if goal.size <= 14 else 14 / goal.size)
    few = coverage(model, build_pruner("random", ratio=0.9), start)["start"]
    assert few["share"] < 50.0 and few["goal_patches"] == pytest.approx(np.mean([g.size for _, _, g in start]))


def test_pruners_inside_the_lm_are_refused_with_their_name(scene):
    model, _, _, frames = scene
    with pytest.raises(ValueError, match="pruner 'fastv' selects inside the LM"):
        coverage(model, build_pruner("fastv", ratio=0.9), frames)


def test_a_missing_run_folder_names_the_expected_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="episodes.jsonl not found: --paths takes a run folder"):
        run_script("goal_coverage", [str(ZOO), "--episodes", "1", "--paths", str(tmp_path)])


def test_the_command_leaves_out_pruners_inside_the_lm_and_writes_the_table(tmp_path, capsys):
    skip_unless_miniworld_renders()
    out = tmp_path / "goal_coverage.md"
    run_script(
        "goal_coverage",
        [str(ZOO), "--episodes", "5", "--pruners", "fastv", "random", "--ratios", "0.0", "--out", str(out)],
    )
    assert "left out (they select inside the LM): fastv" in capsys.readouterr().err
    rows = out.read_text().splitlines()[2:]
    assert rows == ["| random | 0 | start | 100.0 | 100.0 | 1 | 4.0 |"]  # episode 4's start frame: 4 goal patches

"""VLN-CE metrics against hand-computed cases and a brute-force DTW."""

import functools
import math

import numpy as np
import pytest

from eval.metrics import aggregate, dtw_distance, episode_metrics, standard_errors


def brute_dtw(q, r):
    @functools.lru_cache(None)
    def d(i, j):
        c = math.dist(q[i], r[j])
        if i == 0 and j == 0:
            return c
        best = min(d(a, b) for a, b in [(i - 1, j), (i, j - 1), (i - 1, j - 1)] if a >= 0 and b >= 0)
        return c + best

    return d(len(q) - 1, len(r) - 1)


def test_dtw_matches_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, r = rng.normal(size=(12, 3)), rng.normal(size=(7, 3))
        assert dtw_distance(q, r) == pytest.approx(brute_dtw(tuple(map(tuple, q)), tuple(map(tuple, r))), rel=1e-12)


def test_straight_successful_episode():
    ref = np.array([[0.0, 0], [1, 0], [2, 0], [3, 0], [4, 0]])
    pos = np.array([[0.0, 0], [1, 0], [2, 0], [3, 0], [3, 0]])  # last row: STOP (no move)
    m = episode_metrics(pos, ref, goal=np.array([4.0, 0]), stop_called=True)
    assert m["success"] == 1.0 and m["oracle_success"] == 1.0
    assert m["navigation_error"] == pytest.approx(1.0) and m["path_length"] == pytest.approx(3.0)
    assert m["spl"] == pytest.approx(1.0) and m["steps_taken"] == 4 and m["start_goal_distance"] == 4.0
    assert m["dtw"] == pytest.approx(1.0)  # the duplicate STOP row is dropped; r_4 matches q_3
    assert m["ndtw"] == pytest.approx(math.exp(-1.0 / (5 * 3.0))) and m["sdtw"] == pytest.approx(m["ndtw"])


def test_strict_threshold_stop_and_oracle():
    ref = np.array([[0.0, 0], [5, 0]])
    pos = np.array([[0.0, 0], [2, 0], [0, 0]])
    m = episode_metrics(pos, ref, goal=np.array([5.0, 0]), stop_called=True)
    assert m["oracle_success"] == 0.0  # 3.0 is not < 3.0
    m = episode_metrics(np.array([[0.0, 0], [2.5, 0], [0, 0]]), ref, goal=np.array([5.0, 0]), stop_called=True)
    assert m["success"] == 0.0 and m["oracle_success"] == 1.0 and m["oracle_navigation_error"] == 2.5
    m = episode_metrics(np.array([[0.0, 0], [4.5, 0]]), ref, goal=np.array([5.0, 0]), stop_called=False)
    assert m["success"] == 0.0 and m["spl"] == 0.0  # no STOP: no success


def test_geodesic_distance_and_spl():
    pos = np.array([[0.0, 0], [0, 3], [3, 3], [3, 0]])
    goal = np.array([3.0, 0])
    m = episode_metrics(pos, pos, goal, True, distance_to_goal=lambda p: 2.0 * abs(p[0] - 3.0))  # a "geodesic"
    assert m["start_goal_distance"] == 6.0 and m["path_length"] == 9.0 and m["spl"] == pytest.approx(6.0 / 9.0)
    assert m["oracle_navigation_error"] == 0.0


def test_aggregate_and_errors():
    a = {"success": 1.0, "spl": 0.5, "navigation_error": 2.0, "steps_taken": 10}
    b = {"success": 0.0, "spl": 0.0, "navigation_error": 4.0, "steps_taken": 20}
    agg = aggregate([a, b])
    assert agg == {"episodes": 2, "success": 50.0, "spl": 25.0, "navigation_error": 3.0, "steps_taken": 15.0}
    with pytest.raises(ValueError, match="positions"):
        episode_metrics(np.zeros((0, 2)), np.zeros((2, 2)), np.zeros(2), True)
    with pytest.raises(ValueError, match="dtw"):
        episode_metrics(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2), True, dtw="fast")


def test_an_unreachable_goal_is_counted_and_left_out_of_the_means():
    pos = np.array([[0.0, 0.0], [1.0, 0.0]])
    far = episode_metrics(pos, pos, np.array([3.0, 0]), True, distance_to_goal=lambda p: float("inf"))
    assert np.isnan(far["spl"]) and far["navigation_error"] == float("inf")
    near = [{"success": 1.0, "spl": s, "navigation_error": 1.0, "start_goal_distance": 2.0} for s in (0.5, 1.0)]
    agg = aggregate([*near, {k: far[k] for k in near[0]}])
    assert (agg["episodes"], agg["spl"], agg["navigation_error"]) == (3, 75.0, 1.0)  # over the 2 reachable ones
    assert agg["success"] == pytest.approx(200 / 3)  # finite everywhere: every episode counts
    assert agg["non_finite"] == {"spl": 1, "navigation_error": 1, "start_goal_distance": 1}
    assert agg["unreachable_goals"] == 1
    assert standard_errors([*near, {k: far[k] for k in near[0]}])["spl"] == pytest.approx(
        25.0
    )  # std 0.354 of 0.5, 1.0 over sqrt(2)


def test_fastdtw_is_exact_on_short_paths_and_an_upper_bound_on_long_ones():
    pytest.importorskip("fastdtw")
    rng = np.random.default_rng(3)
    q, r = rng.normal(size=(3, 3)), rng.normal(size=(2, 3))
    goal = r[-1]
    exact = episode_metrics(q, r, goal, True, dtw="exact")["dtw"]
    assert episode_metrics(q, r, goal, True, dtw="fastdtw")["dtw"] == pytest.approx(exact, rel=1e-12)
    q, r = np.cumsum(rng.normal(size=(60, 3)), 0), np.cumsum(rng.normal(size=(45, 3)), 0)
    fast, exact = (episode_metrics(q, r, r[-1], True, dtw=d)["dtw"] for d in ("fastdtw", "exact"))
    assert fast >= exact - 1e-9 and fast <= 1.5 * exact


def test_never_moves_stops_at_exactly_the_radius_and_backtracks():
    ref = np.array([[0.0, 0], [2, 0], [5, 0]])
    goal = np.array([5.0, 0])
    still = episode_metrics(np.array([[0.0, 0], [0, 0]]), ref, goal, True)  # STOP at once
    assert still["path_length"] == 0.0 and still["navigation_error"] == 5.0 and still["steps_taken"] == 1
    assert still["spl"] == 0.0 and still["dtw"] == pytest.approx(0 + 2 + 5)  # Q = [start] vs every reference point
    at_radius = episode_metrics(np.array([[0.0, 0], [2, 0], [2, 0]]), ref, goal, True)
    assert at_radius["navigation_error"] == 3.0 and at_radius["success"] == 0.0  # 3.0 m is not < 3.0 m
    back = episode_metrics(np.array([[0.0, 0], [4, 0], [4.5, 0], [1, 0]]), ref, goal, True)  # passes, returns
    assert back["oracle_success"] == 1.0 and back["success"] == 0.0 and back["path_length"] == pytest.approx(8.0)
    ok = episode_metrics(np.array([[0.0, 0], [4, 0], [1, 0], [4, 0]]), ref, goal, True)  # backtracks, succeeds
    assert ok["success"] == 1.0 and ok["spl"] == pytest.approx(5.0 / 10.0)


def test_fastdtw_gives_the_exact_ndtw_on_long_rxr_style_paths():
    pytest.importorskip("fastdtw")
    from eval.envs.miniworld import load_miniworld

    rng, gaps = np.random.default_rng(0), []
    for e in load_miniworld("val_unseen", 6, "rxr"):
        ref = np.asarray(e.dense_reference, dtype=float)  # 46-73 points
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))])
        t = np.arange(0, s[-1], 0.25)
        walk = np.stack([np.interp(t, s, ref[:, i]) for i in range(3)], 1)  # the reference at 0.25 m steps
        sway = walk + np.outer(np.sin(t), [1.0, 0, 0])
        stall = np.repeat(walk, rng.integers(1, 5, len(walk)), axis=0)  # turns in place repeat positions
        wander = np.cumsum(rng.normal(0, 0.25, (60, 3)) * [1, 0, 1], 0)
        detour = np.concatenate([walk[: len(walk) // 2], walk[len(walk) // 2] + wander])
        for q in (sway, stall, detour):
            exact, fast = (episode_metrics(q, ref, e.goal, True, dtw=d) for d in ("exact", "fastdtw"))
            assert fast["dtw"] >= exact["dtw"] - 1e-9  # fastdtw searches a subset of the warping paths
            gaps.append(exact["ndtw"] - fast["ndtw"])
    assert 0 <= min(gaps) and max(gaps) < 1e-4  # within 0.01 nDTW points (2.7e-5 here); fastdtw is never above


def test_fallbacks_of_the_episodes_are_summed():
    recs = [{"success": 1.0, "fallbacks": {}}, {"success": 0.0, "fallbacks": {"unparsed_answer": 2, "queue_dropped": 1}},
            {"success": 0.0, "fallbacks": {"unparsed_answer": 1}}]  # fmt: skip
    agg = aggregate(recs)
    assert agg["fallbacks"] == {"unparsed_answer": 3, "queue_dropped": 1} and agg["episodes_with_fallbacks"] == 2
    assert "fallbacks" not in aggregate([{"success": 1.0}])

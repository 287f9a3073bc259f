"""VLN-CE episode metrics (SR, SPL, OS, NE, nDTW, SDTW), as VLN-CE and habitat-lab define them.

Distances to the goal are euclidean unless the environment passes `distance_to_goal` (geodesic);
path length is always euclidean. Success and oracle success use a strict `< success_distance`.
"""

from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

RATE_KEYS = ("success", "spl", "oracle_success", "ndtw", "sdtw")


def dtw_distance(query: np.ndarray, reference: np.ndarray) -> float:
    """Exact dynamic time warping with euclidean point distance:
    `D[i, j] = |q_i - r_j| + min(D[i-1, j], D[i, j-1], D[i-1, j-1])`, `D[0, 0] = |q_0 - r_0|`."""
    cost = np.linalg.norm(query[:, None, :] - reference[None, :, :], axis=-1)  # (Q, R)
    acc = np.full((len(query) + 1, len(reference) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(query) + 1):
        row, prev = acc[i], acc[i - 1]
        for j in range(1, len(reference) + 1):
            row[j] = cost[i - 1, j - 1] + min(prev[j], row[j - 1], prev[j - 1])
    return float(acc[-1, -1])


def _fastdtw(query: np.ndarray, reference: np.ndarray) -> float:
    try:
        from fastdtw import fastdtw
    except ImportError as err:
        raise ImportError("dtw='fastdtw' needs the fastdtw package: pip install fastdtw") from err
    return float(fastdtw(query, reference, dist=lambda a, b: float(np.linalg.norm(a - b)))[0])


def _as_points(name: str, x, min_rows: int) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < min_rows or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a finite (N >= {min_rows}, d) array of points, got shape {arr.shape}")
    return arr


def episode_metrics(
    positions,
    reference,
    goal,
    stop_called: bool,
    success_distance: float = 3.0,
    dtw: str = "exact",
    distance_to_goal: Callable[[np.ndarray], float] | None = None,
) -> dict:
    """Metrics of one episode. positions `(T+1, d)`: the start, then one row per action (STOP
    included); reference `(R, d)`: the dense reference path (VLN-CE `_gt` locations); goal `(d,)`.

    `nDTW = exp(-DTW(Q, R) / (R * success_distance))` with Q = positions without consecutive
    duplicates; `SPL = success * l / max(l, path_length)` with l the start's distance to the goal;
    `SDTW = success * nDTW`.
    """
    pos = _as_points("positions", positions, 1)
    ref = _as_points("reference", reference, 1)
    goal = np.asarray(goal, dtype=np.float64)
    if goal.shape != (pos.shape[1],) or ref.shape[1] != pos.shape[1]:
        raise ValueError(f"goal {goal.shape} and reference {ref.shape} must match the position dim {pos.shape[1]}")
    if not success_distance > 0:
        raise ValueError(f"success_distance must be > 0, got {success_distance}")
    if dtw not in ("exact", "fastdtw"):
        raise ValueError(f"dtw must be 'exact' or 'fastdtw', got {dtw!r}")
    if distance_to_goal is None:
        dist = np.linalg.norm(pos - goal, axis=1)
    else:
        dist = np.array([float(distance_to_goal(p)) for p in pos])
    path_length = float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum())
    start = float(dist[0])
    success = float(bool(stop_called) and dist[-1] < success_distance)
    keep = np.ones(len(pos), dtype=bool)
    keep[1:] = np.any(pos[1:] != pos[:-1], axis=1)
    query = pos[keep]
    d = dtw_distance(query, ref) if dtw == "exact" else _fastdtw(query, ref)
    ndtw = float(np.exp(-d / (len(ref) * success_distance)))
    return {
        "success": success,
        "spl": success * start / max(start, path_length) if max(start, path_length) > 0 else success,
        "oracle_success": float((dist < success_distance).any()),
        "navigation_error": float(dist[-1]),
        "oracle_navigation_error": float(dist.min()),
        "path_length": path_length,
        "steps_taken": len(pos) - 1,
        "start_goal_distance": start,
        "dtw": d,
        "ndtw": ndtw,
        "sdtw": success * ndtw,
    }


def _numeric_keys(record: dict) -> list[str]:
    """The keys of a record whose values are numbers (booleans excluded): the metrics to average."""
    return [k for k, v in record.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]


def _finite(records: list[dict], key: str) -> np.ndarray:
    values = np.array([r[key] for r in records], dtype=np.float64)
    return values[np.isfinite(values)]


def standard_errors(records: Iterable[dict]) -> dict:
    """Standard error of each `aggregate` mean over its finite values: sample standard deviation (ddof 1) /
    sqrt(n), in the mean's units (rates x100); empty for fewer than 2 episodes, NaN for a metric with fewer than
    2 finite values."""
    records = list(records)
    if len(records) < 2:
        return {}
    out = {}
    for k in _numeric_keys(records[0]):
        values = _finite(records, k)
        se = float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")
        out[k] = 100.0 * se if k in RATE_KEYS else se
    return out


def aggregate(records: Iterable[dict]) -> dict:
    """Means over episodes of every numeric metric, rates (`RATE_KEYS`) reported x100. A non-finite value (a
    goal the start cannot reach: infinite geodesic distance, so SPL and NE are NaN / inf) is left out of its
    metric's mean, as NaVILA's evaluation aggregates (VLN-CE's plain mean would be NaN); `non_finite` counts,
    per metric, the episodes left out, and `unreachable_goals` the episodes with an infinite start distance.
    Records with `fallbacks` (a backend's departures from the authors' protocol) add their totals and
    `episodes_with_fallbacks`."""
    records = list(records)
    if not records:
        return {"episodes": 0}
    out: dict = {"episodes": len(records)}
    dropped = {}
    for k in _numeric_keys(records[0]):
        values = _finite(records, k)
        mean = float(np.mean(values)) if len(values) else float("nan")
        out[k] = 100.0 * mean if k in RATE_KEYS else mean
        if len(values) < len(records):
            dropped[k] = len(records) - len(values)
    if dropped:
        out["non_finite"] = dropped
    if "start_goal_distance" in out:
        out["unreachable_goals"] = sum(not np.isfinite(r["start_goal_distance"]) for r in records)
    if any("fallbacks" in r for r in records):  # steps where the run left the authors' protocol (`Backend.fallback`)
        totals: dict[str, int] = {}
        for r in records:
            for name, n in (r.get("fallbacks") or {}).items():
                totals[name] = totals.get(name, 0) + int(n)
        out["fallbacks"] = totals
        out["episodes_with_fallbacks"] = sum(bool(r.get("fallbacks")) for r in records)
    return out

"""How the embedded agent fails: the episodes of MiniWorld evaluation runs by outcome.

The command line is `tools/failures.py`.

Reads the run folders of `eval/run.py` under the given paths (as `tools/collect.py` finds them),
read-only, and sorts every episode into one outcome, the first that applies:

- `success`: STOP inside the success radius;
- `other_object`: STOP outside it, nearer to another object's surface than to the goal object's and
  within `--near` m of it (the agent went to the wrong object);
- `stopped_after_reaching`: STOP elsewhere, after having been inside the radius (OS but not SR);
- `stopped_short`: STOP elsewhere, never inside the radius;
- `walked_past`: the step limit, after having been inside the radius;
- `searching`: the step limit, never inside the radius.

Where the records lack `final_position` (runs before it was recorded) the episode's actions are
replayed in the run's env (deterministic; `--workers N` replays N run folders at a time). Prints a
markdown table (percent of each run's episodes, runs ordered as in Table I) and writes `failures.md`
and `failures.csv` to `--out` when given.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from eval.analysis.markdown import markdown_table
from eval.analysis.tables import display_name, load_run, method_order, read_yaml
from eval.distributed import spawn_pool
from eval.envs.miniworld import Landmark, MiniWorldVLN, load_miniworld
from zoo.oracle import goal_landmark

OUTCOMES = ("success", "other_object", "stopped_after_reaching", "stopped_short", "walked_past", "searching")


def surface_distance(lm: Landmark, x: float, z: float) -> float:
    """Distance (m) from the floor point (x, z) to the landmark's surface (its footprint circle)."""
    return max(float(np.hypot(lm.x - x, lm.z - z)) - lm.radius, 0.0)


def outcome(record: dict, final: np.ndarray, goal: Landmark, landmarks: list[Landmark], near: float) -> str:
    """The outcome (see the module docstring) of an episode record that ended at `final` (x, y, z)."""
    if near <= 0:
        raise ValueError(f"near must be > 0 m, got {near!r}")
    if record["success"]:
        return "success"
    reached = bool(record["oracle_success"])
    if not (record["actions"] and record["actions"][-1] == 0):
        return "walked_past" if reached else "searching"
    x, z = float(final[0]), float(final[2])
    to_goal = surface_distance(goal, x, z)
    others = [surface_distance(lm, x, z) for lm in landmarks if lm != goal]
    if others and min(others) < min(to_goal, near):
        return "other_object"
    return "stopped_after_reaching" if reached else "stopped_short"


def _env(cfg: dict) -> MiniWorldVLN:
    env = dict(cfg.get("env") or {})
    if env.pop("name", "miniworld") != "miniworld":
        raise ValueError(f"failures needs MiniWorld runs, got env {cfg['env']['name']!r}")
    env["image_size"] = 32  # positions do not depend on the frame size
    return MiniWorldVLN(**env)


def run_outcomes(folder: Path, near: float, warnings: list[str]) -> tuple[str, float, list[str]]:
    """(method, ratio, the outcome of every finished episode) of one run folder."""
    run = load_run(folder, warnings)
    cfg = read_yaml(folder / "config.yaml")
    data = cfg.get("dataset") or {}
    if not str(data.get("name", "")).startswith("miniworld"):
        raise ValueError(f"{folder}: failures needs MiniWorld runs, got dataset {data.get('name')!r}")
    env = _env(cfg)
    episodes = {e.episode_id: e for e in load_miniworld(data["split"], int(data["count"]), data["style"])}
    found = []
    for rec in run.records:
        recorded = rec.get("final_position")
        final = env.replay(episodes[rec["episode_id"]], [] if recorded else rec["actions"])  # starts the episode
        if recorded:
            final = np.asarray(recorded, dtype=np.float64)
        found.append(outcome(rec, final, goal_landmark(env), env.house.landmarks, near))
    return run.method, run.ratio, found


def _outcomes(task: tuple[Path, float]) -> tuple[tuple[str, float, list[str]], list[str]]:
    warnings: list[str] = []
    return run_outcomes(*task, warnings), warnings


def table(rows: list[tuple[str, float, list[str]]]) -> str:
    """Markdown: one row per (method, ratio, outcomes), percent of its episodes per outcome."""
    cells = [
        [display_name(method), f"{ratio:g}", len(found)]
        + [f"{100.0 * found.count(o) / max(len(found), 1):.1f}" for o in OUTCOMES]
        for method, ratio, found in rows
    ]
    return "\n".join(markdown_table(["method", "ratio", "episodes", *OUTCOMES], cells)) + "\n"


def outcome_rows(folders: list[Path], near: float, workers: int = 1) -> tuple[list, list[str]]:
    """Each run folder's (method, ratio, outcomes) in Table I's order, and the warnings; `workers`
    processes replay run folders whose records lack final positions."""
    tasks = [(folder, near) for folder in folders]
    if workers > 1:
        with spawn_pool(min(workers, len(tasks))) as pool:
            done = pool.map(_outcomes, tasks)
    else:
        done = [_outcomes(t) for t in tasks]
    rows, warnings = [row for row, _ in done], [w for _, found in done for w in found]
    rows.sort(key=lambda r: (method_order(r[0]), r[1]))
    return rows, warnings


def write_outputs(rows: list[tuple[str, float, list[str]]], out: str | Path) -> None:
    """`failures.md` (the table) and `failures.csv` (method, ratio, outcome, episodes, percent) in `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "failures.md").write_text(table(rows))
    with open(out / "failures.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "ratio", "outcome", "episodes", "percent"])
        for method, ratio, found in rows:
            for o in OUTCOMES:
                writer.writerow(
                    [method, ratio, o, found.count(o), round(100.0 * found.count(o) / max(len(found), 1), 2)]
                )

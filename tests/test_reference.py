"""A finished run is shown next to the unpruned and random rows of the same agent and episodes."""

import csv
import json
from pathlib import Path

import yaml
from hydra import compose, initialize_config_dir

from eval.analysis.reference import comparison, known_rows, recipe

ROOT = Path(__file__).resolve().parents[1]


def config(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def results(tmp_path, cfg, episodes=3):
    folder = tmp_path / "results" / "bench"
    folder.mkdir(parents=True)
    (folder / "recipe.yaml").write_text(yaml.safe_dump(recipe(cfg)))
    columns = ["dataset", "method", "ratio", "keep", "metric", "value", "stderr", "status", "episodes"]
    cells = [("none", 0.0, "SR", 60.0, 2.5), ("none", 0.0, "SPL", 58.0, 2.4), ("random", 0.9, "SR", 10.0, 1.5),
             ("random", 0.9, "SPL", 8.5, 1.25), ("random", 0.8, "SR", 30.0, 2.0), ("random", 0.8, "SPL", 28.0, 2.0)]  # fmt: skip
    with open(folder / "table1.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for method, ratio, metric, value, se in cells:
            w.writerow(["miniworld_goal", method, ratio, "", metric, value, se, "complete", episodes])
    return tmp_path / "results"


def run_folder(tmp_path, successes):
    folder = tmp_path / "run"
    folder.mkdir()
    lines = [json.dumps({"episode_id": str(i), "success": s, "spl": 0.5 * s}) for i, s in enumerate(successes)]
    (folder / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_the_run_is_shown_with_the_unpruned_and_random_rows_of_its_recipe(tmp_path):
    cfg = config("ratio=0.9")
    lines = comparison(cfg, {"episodes": 3, "success": 100 / 3, "spl": 50 / 3}, run_folder(tmp_path, [1, 0, 0]),
                       results(tmp_path, cfg))  # fmt: skip
    assert lines[1:] == [
        "  this run     SR  33.3 ± 33.3   SPL  16.7 ± 16.7",
        "  unpruned     SR  60.0 ± 2.5   SPL  58.0 ± 2.4",
        "  random r0.9  SR  10.0 ± 1.5   SPL   8.5 ± 1.2",
    ]


def test_nothing_is_shown_for_another_agent_other_episodes_or_a_keep_budget(tmp_path):
    cfg = config("ratio=0.9")
    res = results(tmp_path, cfg)
    assert known_rows(config("ratio=0.9", "model.stop_bias=1.0"), 3, res) is None
    assert known_rows(config("ratio=0.9", "dataset.count=20"), 3, res) is None
    assert known_rows(cfg, 20, res) is None  # a run that finished another number of episodes
    _, rows = known_rows(config("ratio=0.9", "keep=8"), 3, res)
    assert [r["label"] for r in rows] == ["unpruned"]
    _, rows = known_rows(config("ratio=0.8"), 3, res)
    assert rows[1]["SR"] == (30.0, 2.0)


def test_a_setting_added_later_with_a_null_default_keeps_a_recipe_valid(tmp_path):
    cfg = config("ratio=0.9")
    res = results(tmp_path, cfg)
    old = yaml.safe_load((res / "bench" / "recipe.yaml").read_text())
    del old["model"]["vision_tower"]  # a recipe written before the setting existed
    (res / "bench" / "recipe.yaml").write_text(yaml.safe_dump(old))
    assert known_rows(cfg, 3, res) is not None
    assert known_rows(config("ratio=0.9", "model.vision_tower=elsewhere"), 3, res) is None


def test_the_shipped_results_name_the_default_job():
    cfg = config()
    table, rows = known_rows(cfg, 300)
    assert table == ROOT / "results" / "embedded" / "table1.csv"
    assert [r["label"] for r in rows] == ["unpruned", "random r0.9"]

"""Episode sharding and the rank-0 merge of the per-rank records."""

import json

import pytest

from eval.distributed import merge_shards, rank_and_world, shard
from eval.records import RunLog


def test_shards_are_disjoint_balanced_and_cover_everything():
    items = list(range(11))
    parts = [shard(items, r, 3) for r in range(3)]
    assert parts == [[0, 3, 6, 9], [1, 4, 7, 10], [2, 5, 8]]
    assert sorted(sum(parts, [])) == items
    with pytest.raises(ValueError, match="rank must be in"):
        shard(items, 3, 3)


def test_rank_and_world_come_from_torchrun_variables(monkeypatch):
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "4")
    assert rank_and_world() == (1, 4)
    monkeypatch.setenv("RANK", "4")
    with pytest.raises(ValueError, match="RANK=4 WORLD_SIZE=4"):
        rank_and_world()
    monkeypatch.delenv("RANK")
    monkeypatch.delenv("WORLD_SIZE")
    assert rank_and_world() == (0, 1)


def test_merge_keeps_dataset_order_earlier_records_and_removes_shards(tmp_path):
    RunLog(tmp_path).append({"episode_id": "c", "spl": 0.5, "success": 1.0})
    RunLog(tmp_path, name="episodes.rank0.jsonl").append({"episode_id": "a", "spl": 1.0, "success": 1.0})
    r1 = RunLog(tmp_path, name="episodes.rank1.jsonl")
    r1.append({"episode_id": "b", "spl": 0.0, "success": 0.0})
    r1.append({"episode_id": "c", "spl": 0.9, "success": 1.0})  # already merged before: the first one wins
    log = merge_shards(tmp_path, ["a", "b", "c"])
    assert [r["episode_id"] for r in log.records] == ["a", "b", "c"]
    assert log.records[2]["spl"] == 0.5 and not list(tmp_path.glob("episodes.rank*"))
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(x)["episode_id"] for x in lines] == ["a", "b", "c"]

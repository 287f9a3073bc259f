"""Episode sharding and the rank-0 merge of the per-rank records."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eval.distributed import merge_shards, rank_and_world, shard, spawn_pool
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


POOL_SCRIPT = """
import sys, time
sys.path.insert(0, {root!r})
from eval.distributed import spawn_pool

def work(_):
    time.sleep(120)

if __name__ == "__main__":
    with spawn_pool(2) as pool:
        pending = pool.map_async(work, range(2))
        print(" ".join(str(p.pid) for p in pool._pool), flush=True)
        pending.get()
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_a_killed_parent_takes_its_spawned_workers_with_it(tmp_path):
    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT.format(root=str(Path(__file__).resolve().parents[1])))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert len(workers) == 2 and all(_alive(p) for p in workers)
    parent.send_signal(signal.SIGTERM)
    assert parent.wait(timeout=30) == 128 + signal.SIGTERM
    deadline = time.time() + 20
    while any(_alive(p) for p in workers) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers)  # without the handler they sleep on for 2 minutes


def test_spawn_pool_rejects_no_workers():
    with pytest.raises(ValueError, match="n must be >= 1, got 0"):
        with spawn_pool(0):
            pass

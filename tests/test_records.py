"""Resumable run records: append, reload, truncated last line, summary."""

import json

import pytest

from eval.records import RunLog


def test_append_reload_and_summary(tmp_path):
    log = RunLog(tmp_path)
    log.append({"episode_id": "1", "success": 1.0, "spl": 0.5})
    log.append({"episode_id": "2", "success": 0.0, "spl": 0.0})
    again = RunLog(tmp_path)
    assert again.done_ids() == {"1", "2"}
    s = again.write_summary(pruner="ours")
    assert s == {"episodes": 2, "success": 50.0, "spl": 25.0, "pruner": "ours"}
    assert json.loads((tmp_path / "summary.json").read_text()) == s


def test_truncated_last_line_is_dropped_with_a_warning(tmp_path):
    log = RunLog(tmp_path)
    log.append({"episode_id": "1", "success": 1.0, "spl": 1.0})
    with open(log.path, "a") as f:
        f.write('{"episode_id": "2", "succ')  # killed mid-write
    with pytest.warns(UserWarning, match="truncated last line"):
        again = RunLog(tmp_path)
    assert again.done_ids() == {"1"}
    again.append({"episode_id": "2", "success": 0.0, "spl": 0.0})
    assert RunLog(tmp_path).done_ids() == {"1", "2"}


def test_corrupt_middle_line_raises(tmp_path):
    rec = '{"episode_id": "%s", "success": 0, "spl": 0}\n'
    (tmp_path / "episodes.jsonl").write_text(rec % 1 + "not json\n" + rec % 3)
    with pytest.raises(ValueError, match="line 2 is not valid JSON"):
        RunLog(tmp_path)
    with pytest.raises(ValueError, match="episode_id"):
        RunLog(tmp_path / "new").append({"success": 1.0})


@pytest.mark.parametrize(
    "line, what",
    [
        ("42", "a JSON number"),
        ('{"success": 1}', "missing episode_id, spl"),
        ('["1"]', "a JSON array"),
        ("null", "a JSON null"),
    ],
)
def test_a_line_that_is_not_a_record_names_the_file_and_the_line(tmp_path, line, what):
    rec = '{"episode_id": "1", "success": 1, "spl": 1}\n'
    (tmp_path / "episodes.jsonl").write_text(rec + line + "\n" + rec.replace('"1"', '"2"'))
    with pytest.raises(ValueError, match=f"episodes.jsonl: line 2 is not an episode record \\({what}"):
        RunLog(tmp_path)

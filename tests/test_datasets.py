"""VLN-CE readers on the real val_unseen samples in tests/fixtures/vlnce (R2R) and a synthetic RxR file."""

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from eval.datasets import load_episodes, r2r_files, rxr_files
from eval.metrics import episode_metrics

FIX = Path(__file__).parent / "fixtures" / "vlnce"
R2R = FIX / "r2r_vlnce_v1-3_preprocessed_val_unseen_sample.json"
R2R_GT = FIX / "r2r_vlnce_v1-3_preprocessed_val_unseen_gt_sample.json"


def test_r2r_sample_reads_with_ground_truth():
    eps = load_episodes(R2R, R2R_GT)
    assert len(eps) == 30 and eps[0].episode_id == "1" and eps[0].trajectory_id == "15"
    e = eps[0]
    assert e.instruction.startswith("Exit the bedroom and turn left.")
    assert np.allclose(e.reference_path[0], e.start_position) and np.allclose(e.reference_path[-1], e.goal)
    assert e.goal_radius == 3.0 and e.geodesic_distance == pytest.approx(7.9608235359191895)
    assert len(e.gt_locations) == sum(a == 1 for a in e.gt_actions) + 1 and e.gt_actions[-1] == 0
    assert all(x.gt_locations is not None for x in eps)


def test_following_the_ground_truth_scores_perfectly():
    for e in load_episodes(R2R, R2R_GT)[:5]:
        m = episode_metrics(e.gt_locations, e.dense_reference, e.goal, stop_called=True)
        assert m["success"] == 1.0 and m["ndtw"] == pytest.approx(1.0)
        assert m["spl"] == pytest.approx(m["start_goal_distance"] / m["path_length"])  # euclidean l < path


def test_minimal_release_reads_too():
    eps = load_episodes(FIX / "r2r_vlnce_v1-3_val_unseen_sample.json")
    assert len(eps) == 30 and eps[0].gt_locations is None
    assert np.array_equal(eps[0].dense_reference, eps[0].reference_path)


def test_rxr_schema_and_language_filter(tmp_path):
    base = json.loads(R2R.read_text())["episodes"][:3]
    for ep, lang in zip(base, ["en-US", "hi-IN", "en-IN"]):
        ep["episode_id"] = str(ep["episode_id"])
        ep["instruction"] = {"instruction_id": "7", "instruction_text": "walk", "language": lang}
        ep["info"] = {"role": "guide"}
    path = tmp_path / "val_unseen_guide.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump({"episodes": base}, f)
    eps = load_episodes(path, languages=("en-US", "en-IN"))
    assert [e.language for e in eps] == ["en-US", "en-IN"] and eps[0].geodesic_distance is None


def test_paths_and_errors(tmp_path):
    assert r2r_files("data", "val_unseen")[0] == Path("data/R2R_VLNCE_v1-3_preprocessed/val_unseen/val_unseen.json.gz")
    assert rxr_files("d", "val_unseen")[1] == Path("d/RxR_VLNCE_v0/val_unseen/val_unseen_guide_gt.json.gz")
    with pytest.raises(FileNotFoundError, match=r"val_unseen.json.gz: download the VLN-CE episodes"):
        load_episodes(r2r_files(tmp_path, "val_unseen")[0])
    with pytest.raises(ValueError, match="role"):
        rxr_files("d", "val_unseen", role="teacher")
    broken = tmp_path / "broken.json"
    broken.write_text('{"episodes": [\n  {"episode_id": 1,}]}')
    with pytest.raises(ValueError, match=r"broken.json: not VLN-CE data \(invalid JSON at line 2"):
        load_episodes(broken)
    cut = tmp_path / "cut.json.gz"
    cut.write_bytes(gzip.compress(b'{"episodes": []}')[:12])  # an interrupted download
    with pytest.raises(ValueError, match="cut.json.gz: cannot be read as gzipped JSON"):
        load_episodes(cut)
    gt = tmp_path / "gt.json"
    gt.write_text(json.dumps({"1": {"locations": [[0, 0, 0]], "actions": [0], "forward_steps": 0}}))
    with pytest.raises(KeyError, match="no ground truth for episodes"):
        load_episodes(R2R, gt)

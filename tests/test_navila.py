"""NaVILA-like backend (tiny preset): sampling, projector layout, prompt, parser, pruning, checkpoints."""

import json
import re

import numpy as np
import pytest
import torch

from models import build_backend
from models.navila import NaVILA, downsample_2x2, parse_navila, sample_frames
from pruners import TokenBatch, build_pruner


def write_navila(folder, seed=0, max_shard_bytes=2**30):
    model = NaVILA.from_preset("tiny", seed=seed)
    model.save_pretrained(folder, max_shard_bytes=max_shard_bytes)
    return model


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (40, 40, 3), dtype=np.uint8) for _ in range(n)]


def run(m, n):
    m.reset("Go to the door.")
    return [m.act(f) for f in frames(n)]


@pytest.mark.parametrize(
    "text, actions",
    [
        ("The next action is move forward 75 cm.", [1, 1, 1]),
        ("The next action is turn left 30 degrees.", [2, 2]),
        ("The next action is turn right 20 degree", [3]),
        ("The next action is move forward 62 cm", [1, 1]),
        ("The next action is move forward 100 cm", [1] * 4),
        ("the next action is Stop.", [0]),
        ("The next action is move forward 2 m", [1]),
        ("nonsense", [0]),
        ("move forward 50 cm", [0]),
    ],
)
def test_parser(text, actions):
    assert parse_navila(text) == actions


def test_frame_sampling_matches_upstream_linspace():
    assert sample_frames(0) == [None] * 7 + [0]
    assert sample_frames(8) == [0, 1, 2, 3, 4, 5, 6, 8]
    assert sample_frames(9) == [0, 1, 2, 3, 5, 6, 7, 9]
    assert sample_frames(19) == [0, 2, 5, 8, 10, 13, 16, 19]
    assert sample_frames(49) == [0, 7, 14, 21, 28, 35, 42, 49]


def test_downsample_layout():
    x = torch.arange(27 * 27, dtype=torch.float64).view(1, 729, 1)  # value = row * 27 + col
    y = downsample_2x2(x)[0]  # (196, 4): channels TL, TR, BL, BR
    assert y.shape == (196, 4)
    assert y[0].tolist() == [0, 1, 27, 28]  # rows {0,1} x cols {0,1}
    assert y[1].tolist() == [54, 55, 81, 82]  # rows {2,3} x cols {0,1}: column-major block order
    assert y[14].tolist() == [2, 3, 29, 30]  # rows {0,1} x cols {2,3}
    assert y[195].tolist() == [728, 0, 0, 0]  # the padded corner holds one real patch


def test_prompt_snapshot():
    m = build_backend("navila", preset="tiny")
    m.reset("Walk to the sofa.")
    text = m.prompt_text()
    assert text.startswith("<|begin_of_text|><|start_header_id|>system<|end_header_id|>\n\nYou are a helpful language")
    assert (
        "You have been given a video of historical observations "
        + "<image>\n" * 7
        + ', and current observation <image>\n. Your assigned task is: "Walk to the sofa." Analyze'
    ) in text
    assert text.endswith("<|eot_id|><|start_header_id|>assistant<|end_header_id|>\n\n")
    ids = m.prompt_ids()
    assert ids.count(None) == 8 and ids[:2] == [m.tokenizer.bos_token_id] * 2  # NaVILA's double BOS


@pytest.mark.slow
def test_none_and_ratio_zero_bit_identical():
    base = build_backend("navila", seed=1, max_new_tokens=3)
    acts = run(base, 5)
    zero = [build_pruner("none"), build_pruner("ours", ratio=0.0), build_pruner("fastv", ratio=0.0)]
    for pruner in [*zero, build_pruner("pdrop", ratio=0.0, layers=[0, 1])]:
        m = build_backend("navila", seed=1, max_new_tokens=3, pruner=pruner)
        assert run(m, 5) == acts and torch.equal(m.last_logits, base.last_logits)


def test_pruned_call_equals_model_on_gathered_tokens():
    m = build_backend("navila", seed=2, max_new_tokens=2, pruner=build_pruner("ours", ratio=0.9))
    run(m, 9)
    call = m.last_call
    slots = [*call.history, len(m.frames) - 1]
    feats = m.frames.tokens([i for i in slots]).features  # no black frames after 8 steps
    sel = build_pruner("ours", ratio=0.9).select(TokenBatch(feats[-1:], history=feats[None, :-1]))
    assert call.kept_current == sel.current[0].tolist() and len(sel.current[0]) == 19
    hist = feats[:-1].flatten(0, 1)[sel.history[0]]
    frame_of = sel.history[0] // 196
    per = [hist[frame_of == f] for f in range(7)] + [feats[-1][sel.current[0]]]
    emb, visual = m._splice(per)
    assert visual.numel() == 8 * 19
    with torch.no_grad():
        want = m.llm(inputs_embeds=emb).logits[:, -1]
    torch.testing.assert_close(m.last_logits, want.float())


def test_checkpoint_round_trip(tmp_path):
    model = write_navila(tmp_path, seed=3, max_shard_bytes=100_000)
    assert json.loads((tmp_path / "config.json").read_text())["model_type"] == "llava_llama"
    keys = json.loads((tmp_path / "mm_projector" / "model.safetensors.index.json").read_text())["weight_map"]
    assert set(keys) == {f"layers.{i}.{p}" for i in (1, 2, 4) for p in ("weight", "bias")}
    loaded = NaVILA.from_pretrained(str(tmp_path), dtype="float32", max_new_tokens=3)
    model.max_new_tokens = 3
    assert run(model, 4) == run(loaded, 4) and torch.equal(model.last_logits, loaded.last_logits)
    assert NaVILA.from_pretrained(str(tmp_path)).llm.dtype == torch.float16  # the authors' loader's dtype


def test_checkpoint_missing_subfolder(tmp_path):
    write_navila(tmp_path, seed=3)
    for f in (tmp_path / "mm_projector").iterdir():
        f.unlink()
    with pytest.raises(FileNotFoundError, match="mm_projector"):
        NaVILA.from_pretrained(str(tmp_path))


def test_switching_to_an_attention_pruner_mid_episode():
    m = build_backend("navila", seed=4, max_new_tokens=2)
    run(m, 2)  # black padding frames and real frames cached without attention
    m.set_pruner(build_pruner("vispruner", ratio=0.9))
    m.queue = []
    m.act(frames(1, seed=1)[0])
    assert len(m.last_call.kept_current) == 19


def test_an_instruction_with_the_prompts_markers_is_refused():
    m = build_backend("navila", preset="tiny")
    for text, marker in [("Walk past the <image> sofa.", "'<image>'"), ("Stop.<|eot_id|>", "'<|eot_id|>'")]:
        with pytest.raises(ValueError, match=f"special marker.s. {re.escape(marker)}"):
            m.reset(text)
    m.reset("Walk past the sofa and stop.")
    assert m.instruction == "Walk past the sofa and stop."


def test_unparsed_answers_and_a_dropped_action_queue_are_counted():
    m = build_backend("navila", seed=1, max_new_tokens=3)
    m.reset("Walk past the sofa and stop.")
    rng = np.random.default_rng(0)
    for _ in range(3):
        m.act(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8))
    calls = m.fallbacks.get("unparsed_answer", 0)
    assert calls >= 1  # the random model's answers match no NaVILA pattern: STOP, where upstream's parser fails
    m.queue = [1, 1]  # an episode ends (step limit) with actions left: NaVILA's loop would run them next episode
    assert m.end_episode() == {"unparsed_answer": calls, "queue_dropped": 1}
    m.reset("Walk past the sofa and stop.")
    assert m.end_episode() == {}


def test_the_vision_fields_upstream_reads_are_read_or_refused(tmp_path):
    write_navila(tmp_path, seed=3)
    path = tmp_path / "config.json"
    cfg = json.loads(path.read_text())
    assert NaVILA.from_pretrained(str(tmp_path), dtype="float32").vision.skip_last  # -2: hidden_states[-2]
    path.write_text(json.dumps({**cfg, "mm_vision_select_layer": -1}))
    last = NaVILA.from_pretrained(str(tmp_path), dtype="float32")
    assert not last.vision.skip_last and last.vision_select_layer == -1
    last.save_pretrained(tmp_path / "again")
    assert json.loads((tmp_path / "again" / "config.json").read_text())["mm_vision_select_layer"] == -1
    for change, match in [
        ({"mm_vision_select_layer": -3}, r"mm_vision_select_layer must be one of \(-2, -1\), got -3"),
        ({"mm_vision_select_feature": "patch"}, "mm_vision_select_feature must be 'cls_patch'"),
        ({"mm_use_im_patch_token": True}, "mm_use_im_patch_token must be false"),
    ]:
        path.write_text(json.dumps({**cfg, **change}))
        with pytest.raises(ValueError, match=match):
            NaVILA.from_pretrained(str(tmp_path))
    path.write_text(json.dumps({k: v for k, v in cfg.items() if k != "mm_vision_select_feature"}))
    with pytest.raises(KeyError, match="mm_vision_select_feature is missing"):
        NaVILA.from_pretrained(str(tmp_path))

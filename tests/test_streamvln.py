"""StreamVLN-like backend (tiny preset): prompts, parsing, caches and pruning integration."""

import numpy as np
import pytest
import torch
from transformers import SiglipVisionConfig

from models import build_backend, list_backends
from models.streamvln import chat, history_indices, parse_actions, stop_token_ids, user_turn
from models.vision import SiglipTower, resize_frame
from pruners import TokenBatch, build_pruner
from pruners.vispruner import siglip_attention_scores

INSTR = "Walk past the table and stop at the door."


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(n)]


def tiny(**kw):
    """The tiny preset with 8-step windows and short decoding, so a window opens after 8 steps."""
    return build_backend("streamvln", preset="tiny", window=8, max_new_tokens=4, **kw)


def run(model, n, seed=0):
    model.reset(INSTR)
    return [model.act(f) for f in frames(n, seed)]


def test_prompt_snapshots_match_upstream_templates():
    first = (
        "You are an autonomous navigation assistant. Your task is to Walk past the table and stop at the door. "
        "Devise an action sequence to follow the instruction using the four actions: TURN LEFT (←) or TURN RIGHT (→) "
        "by 15 degrees, MOVE FORWARD (↑) by 25 centimeters, or STOP. you can see <image>."
    )
    assert user_turn(INSTR, memory=False) == first
    assert user_turn(INSTR, memory=True) == first.replace(
        "or STOP. you", "or STOP. These are your historical observations <memory>. you"
    )
    assert user_turn(None, memory=False) == "you can see <image>."
    m = tiny()
    m.reset(INSTR)
    assert m.prompt_text(True, False) == (
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n"
        + first
        + "<|im_end|>\n<|im_start|>assistant\n<|im_end|>\n"
    )
    assert m.prompt_text(False, False) == chat("user", "you can see <image>.") + "<|im_start|>assistant\n<|im_end|>\n"


@pytest.mark.parametrize(
    "text, actions",
    [
        ("<|im_start|>assistant\n↑↑←→<|im_end|>", [1, 1, 2, 3]),
        ("STOP", [0]),
        ("→ then STOP", [3, 0]),
        ("garbage", [0]),
        ("", [0]),
        ("stop ↑", [1]),
    ],
)
def test_parse_actions(text, actions):
    assert parse_actions(text) == actions


def test_history_sampling():
    assert history_indices(0, 8) == []
    assert history_indices(32, 8) == [0, 4, 8, 12, 16, 20, 24, 28]
    assert history_indices(64, 8) == list(range(0, 64, 8))
    assert history_indices(5, 8) == [0, 1, 2, 3, 4]
    assert len(history_indices(33, 8)) == 9  # off-window call (upstream crashes here): stride 4 over 33 frames


def test_registry_and_bad_input():
    assert list_backends() == ["navila", "streamvln"]
    with pytest.raises(KeyError, match="valid names: navila, streamvln"):
        build_backend("nope")
    with pytest.raises(ValueError, match="valid presets"):
        build_backend("streamvln", preset="huge")
    with pytest.raises(ValueError, match="uint8 RGB"):
        resize_frame(np.zeros((4, 4)), 384)
    with pytest.raises(ValueError, match="needs kv_cache: true"):
        build_backend("streamvln", pruner=build_pruner("fastv"), kv_cache=False)
    with pytest.raises(ValueError, match="'dycoke' needs kv_cache: true"):  # its decode-time KV selection
        build_backend("streamvln", pruner=build_pruner("dycoke", kv_layer=2), kv_cache=False)
    build_backend("streamvln", pruner=build_pruner("dycoke", kv_prune=False), kv_cache=False)  # stage 1 alone


def test_tower_attention_matches_eager_attention():
    cfg = SiglipVisionConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=56,
        patch_size=14,
        vision_use_head=False,
        attn_implementation="eager",
    )
    torch.manual_seed(0)
    tower = SiglipTower(cfg).eval()
    x = torch.randn(2, 3, 56, 56)
    feats, att = tower.encode(x, attention=True)
    ref = tower.vision_tower(x, output_hidden_states=True, output_attentions=True)
    torch.testing.assert_close(feats, ref.hidden_states[-1])
    torch.testing.assert_close(att, siglip_attention_scores(ref.attentions[-1]))


@pytest.mark.slow
def test_ratio_zero_and_none_are_bit_identical_to_unpruned():
    base = tiny(seed=1)
    acts = run(base, 10)
    logits = base.last_logits.clone()
    for pruner in [
        build_pruner("none", ratio=0.9),
        build_pruner("ours", ratio=0.0),
        build_pruner("fastv", ratio=0.0),
        build_pruner("sparsevlm", ratio=0.0, layers=(0, 1, 2)),
        build_pruner("pdrop", ratio=0.0, layers=(0, 1, 2)),
        build_pruner("tome", ratio=0.0),
    ]:
        m = tiny(seed=1, pruner=pruner)
        assert run(m, 10) == acts
        assert torch.equal(m.last_logits, logits)


def test_pruned_call_equals_model_on_gathered_tokens():
    m = tiny(seed=2, pruner=build_pruner("ours", ratio=0.9))
    run(m, 9)  # random weights say STOP every step: the call at step 8 opens a window with history
    call = m.last_call
    assert call.step == 8 and call.history == list(range(8))
    cur, hist = m.frames.tokens([8]), m.frames.tokens(list(range(8)))
    sel = build_pruner("ours", ratio=0.9).select(TokenBatch(cur.features, history=hist.features[None]))
    assert call.kept_current == sel.current[0].tolist() and len(sel.current[0]) == 72
    assert call.kept_history == sel.history[0].tolist() and len(sel.history[0]) == 8 * 72
    img = m.mm_projector(cur.features[0, sel.current[0]])
    mem = m.mm_projector(hist.features.flatten(0, 1)[sel.history[0]])
    emb, visual, offsets = m.embed_prompt(m.prompt_text(True, True), img, mem)
    assert visual.numel() == 9 * 72 and torch.equal(offsets, torch.arange(emb.shape[1]))
    with torch.no_grad():
        want = m.llm(inputs_embeds=emb).logits[:, -1]
    torch.testing.assert_close(m.last_logits, want.float())  # the step-8 call opened its window


def test_keep_positions_call_equals_unpruned_prompt_with_rows_removed():
    """With `keep_positions` the pruned call's logits are the LLM's on the unpruned prompt's rows that
    survive (text + kept tokens) at their unpruned positions."""
    m = tiny(seed=2, pruner=build_pruner("ours", ratio=0.9), keep_positions=True)
    run(m, 9)
    call = m.last_call
    cur, hist = m.frames.tokens([8]), m.frames.tokens(list(range(8)))
    img, mem = m.mm_projector(cur.features[0]), m.mm_projector(hist.features.flatten(0, 1))
    full, visual, offsets = m.embed_prompt(m.prompt_text(True, True), img, mem)  # every token, unpruned
    assert torch.equal(offsets, torch.arange(full.shape[1]))
    drop = torch.ones(full.shape[1], dtype=torch.bool)
    drop[visual] = False
    mem_start, img_start = int(visual[0]), int(visual[8 * 729])
    drop[mem_start + torch.tensor(call.kept_history)] = True
    drop[img_start + torch.tensor(call.kept_current)] = True
    rows = drop.nonzero().flatten()
    with torch.no_grad():
        want = m.llm(inputs_embeds=full[:, rows], position_ids=rows[None]).logits[:, -1]
    torch.testing.assert_close(m.last_logits, want.float(), rtol=1e-4, atol=1e-5)
    plain = tiny(seed=2, pruner=build_pruner("ours", ratio=0.9))
    run(plain, 9)
    assert not torch.allclose(plain.last_logits, m.last_logits)  # renumbered positions give other logits


def test_keep_positions_without_pruning_changes_nothing():
    a, b = tiny(seed=4), tiny(seed=4, keep_positions=True, pruner=build_pruner("ours", ratio=0.0))
    assert run(a, 12) == run(b, 12)
    assert torch.equal(a.last_logits, b.last_logits)


@pytest.mark.slow
def test_keep_positions_kv_cache_equals_recompute():
    make = dict(seed=3, keep_positions=True, pruner=build_pruner("divprune", ratio=0.8))
    a, b = tiny(**make), tiny(**make, kv_cache=False)
    assert run(a, 12) == run(b, 12)
    torch.testing.assert_close(a.last_logits, b.last_logits, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_kv_cache_equals_recompute():
    a, b = tiny(seed=3), tiny(seed=3, kv_cache=False)
    assert run(a, 12) == run(b, 12)
    torch.testing.assert_close(a.last_logits, b.last_logits, rtol=1e-4, atol=1e-5)


def test_each_frame_is_encoded_once_per_episode():
    m = tiny(seed=4)
    seen = []
    encode = m.frames.encode
    m.frames.encode = lambda pixels: (seen.append(pixels.shape[0]), encode(pixels))[1]
    run(m, 25)
    assert sum(seen) == len(m.frames.encoded)  # no frame went through the tower twice
    windows = [c for c in range(1, 25) if c % 8 == 0]
    assert set(range(8)) <= set(m.frames.encoded) or not windows  # the step-8 window read frames 0..7


def test_deferred_frames_give_the_same_actions_and_render_only_the_frames_read():
    def chunked(m):  # a call every 4 steps, as a trained agent's
        call = m.call
        m.call = lambda: (call() + [1, 1, 1, 1])[:4]
        return m

    eager = run(chunked(tiny(seed=4)), 25)
    m, rendered = chunked(tiny(seed=4)), []
    m.reset(INSTR)

    def deferred(i, frame):
        return lambda: (rendered.append(i), frame)[1]

    assert [m.act(deferred(i, f)) for i, f in enumerate(frames(25))] == eager
    assert sorted(rendered) == sorted(m.frames.encoded) and len(rendered) < 25  # each read frame rendered once


def test_post_projector_pruning_selects_on_projected_tokens():
    m = tiny(seed=5, pruner=build_pruner("divprune", ratio=0.9), prune_at="post_projector")
    run(m, 1)
    cur = m.frames.tokens([0])
    with torch.no_grad():
        want = build_pruner("divprune", ratio=0.9).select(TokenBatch(m.mm_projector(cur.features))).current[0]
    assert m.last_call.kept_current == want.tolist()
    with pytest.raises(ValueError, match="prune_at"):
        tiny(prune_at="inside")


def test_switching_to_an_attention_pruner_reencodes_cached_frames():
    m = tiny(seed=6)
    run(m, 2)  # frames cached without the attention signal
    m.set_pruner(build_pruner("vispruner", ratio=0.9))
    m.act(frames(1, seed=1)[0])
    assert len(m.last_call.kept_current) == 72
    assert all(att is not None for _, att in m.frames.encoded.values())


def test_frames_cached_with_and_without_attention_mix_for_a_pruner_that_reads_none():
    m = tiny(seed=7, pruner=build_pruner("vispruner", ratio=0.9))
    run(m, 2)  # cached with attention
    m.set_pruner(build_pruner("ours", ratio=0.9))
    m.frames.add(frames(1, seed=2)[0])
    mixed = m.frames.tokens([0, 1, 2])  # frame 2 encoded now, without attention
    assert mixed.attention is None and mixed.features.shape[0] == 3
    assert torch.equal(mixed.features[:2], m.frames.tokens([0, 1]).features)


def test_zoo_preset_calls_every_4_steps_with_4_memory_frames_of_64_tokens():
    m = build_backend("streamvln", preset="zoo_miniworld", pruner=build_pruner("ours", ratio=0.9))
    assert (m.grid, m.window_size, m.num_history, m.spatial_pool) == (8, 4, 4, "none")
    m.reset("go to the red box and stop.")
    calls = []
    for t, f in enumerate(frames(9, seed=3)):
        m.act(f)
        if m.last_call is not None and m.last_call.step == t:
            calls.append((t, m.last_call.history, len(m.last_call.kept_current)))
    assert (8, [0, 2, 4, 6], 6) in calls  # a window start: 4 memory frames, 6 of 64 tokens kept at ratio 0.9


def test_window_mask_matches_a_loop_reference():
    from models.vision import window_mask

    grid, radius = 4, 1
    mask = window_mask(grid, radius, torch.float64)[0, 0]
    for i in range(grid * grid):
        for j in range(grid * grid):
            near = abs(i // grid - j // grid) <= radius and abs(i % grid - j % grid) <= radius
            assert mask[i, j].item() == (0.0 if near else torch.finfo(torch.float64).min)


def _tower(window, layers=2):
    cfg = SiglipVisionConfig(
        image_size=56,
        patch_size=14,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=layers,
        num_attention_heads=2,
        vision_use_head=False,
    )
    torch.manual_seed(0)
    return SiglipTower(cfg, window=window).eval()


def test_a_windowed_tower_keeps_tokens_local_and_a_wide_window_is_global_attention():
    pixels = torch.rand(1, 3, 56, 56) * 2 - 1
    poked = pixels.clone()
    poked[:, :, :14, :14] = -pixels[:, :, :14, :14]  # patch (0, 0) of the 4 x 4 grid
    with torch.no_grad():
        glob, wide = _tower(None).encode(pixels)[0], _tower(3).encode(pixels)[0]
        assert torch.allclose(glob, wide, atol=1e-5)
        moved = (_tower(1).encode(poked)[0] - _tower(1).encode(pixels)[0]).abs().amax(-1)[0].view(4, 4)
        far = (_tower(None).encode(poked)[0] - glob).abs().amax(-1)[0].view(4, 4)
    # two layers of radius-1 windows: patch (0, 0) reaches two rows and columns, never row or column 3
    assert (moved[:3, :3] > 0).all() and (moved[3, :] == 0).all() and (moved[:, 3] == 0).all()
    assert (far > 0).all()
    with pytest.raises(ValueError, match="vision window must be None or an int >= 0"):
        _tower(-1)


def test_received_attention_under_a_zero_window_is_uniform():
    """Each patch attends only to itself, so every patch receives 1 / N of the attention."""
    with torch.no_grad():
        _, scores = _tower(0).encode(torch.rand(2, 3, 56, 56), attention=True)
    assert torch.allclose(scores, torch.full((2, 16), 1 / 16), atol=1e-6)


def test_stop_token_ids_are_the_tokens_that_begin_a_stop():
    tok = tiny().tokenizer
    ref = [i for i in range(len(tok)) if tok.decode([i]).lstrip(" ") in ("S", "ST", "STO", "STOP")]
    assert stop_token_ids(tok) == ref and len(ref) >= 2
    assert tok.convert_tokens_to_ids("ST") in ref and tok.convert_tokens_to_ids("OP") not in ref


@pytest.mark.parametrize("bias", [0.0, 0.7, 1e4, -1e4])
def test_stop_bias_is_added_to_the_stop_logits_while_decoding(bias):
    """The first decoded token is argmax(prefill logits + bias on the STOP-starting tokens); the
    recorded prefill logits stay unbiased; +-1e4 forces / forbids a STOP start at every token."""
    base, m = tiny(seed=2), tiny(seed=2, stop_bias=bias)
    base.reset(INSTR)
    m.reset(INSTR)
    f = frames(1, seed=5)[0]
    base.act(f)
    action = m.act(f)
    assert torch.equal(m.last_logits, base.last_logits)
    shifted = base.last_logits.double().clone()
    shifted[..., stop_token_ids(m.tokenizer)] += bias
    assert m.last_call.output.startswith(m.tokenizer.decode([int(shifted.argmax(-1))]))
    if bias == 1e4:
        assert action == 0 and m.last_call.output.lstrip(" ").startswith("S")
    if bias == -1e4:
        assert "S" not in m.last_call.output  # every vocabulary token with an S begins a STOP
    if bias == 0.0:
        assert m.last_call.output == base.last_call.output


def test_a_preset_takes_its_input_size_from_vision():
    from models.streamvln import StreamVLN

    m = StreamVLN.from_preset("zoo_miniworld", vision={"num_hidden_layers": 1, "image_size": 168}, num_history=2)
    assert (m.grid, m.num_history, m.vision.config.image_size, m.frames.image_size) == (12, 2, 168, 168)
    m.reset("go to the red box and stop.")
    m.act(frames(1)[0])
    assert m.last_call.prompt_tokens > 144  # the current frame's 12 x 12 patches
    for bad in (13, 0, "168"):
        with pytest.raises(ValueError, match=f"image_size must be an int >= the patch size 14, got {bad!r}"):
            StreamVLN.from_preset("zoo_miniworld", vision={"image_size": bad})


def test_a_window_opened_off_its_grid_is_counted_as_a_fallback():
    def chunked(m, n):  # every call plans n actions
        call = m.call
        m.call = lambda: (call() + [1] * n)[:n]
        return m

    m = chunked(tiny(seed=4), 3)  # calls at 0, 3, 6, then 9: the window of step 8 opens at 9
    run(m, 24)
    firsts = [c for c in range(0, 24, 3) if c // 8 != (c - 3) // 8 or c == 0]  # a call's step in a new window
    assert m.end_episode() == {"window_start_off_grid": sum(c % 8 != 0 for c in firsts)} != {}
    aligned = chunked(tiny(seed=4), 4)
    run(aligned, 24)
    assert aligned.end_episode() == {}


@pytest.mark.parametrize("attention", ["sdpa", "eager"])
def test_the_tower_runs_the_attention_it_is_given_bit_for_bit_in_bfloat16(attention):
    from transformers import SiglipVisionModel

    m = tiny(seed=2, vision_attention=attention).to(torch.bfloat16)
    tower = m.vision.vision_tower
    stock = SiglipVisionModel(tower.config).to(torch.bfloat16).eval()  # the authors' tower runs eager attention
    stock.load_state_dict(tower.state_dict())
    assert stock.config._attn_implementation == attention
    pixels = (torch.rand(2, 3, 384, 384, generator=torch.Generator().manual_seed(0)) * 2 - 1).bfloat16()
    with torch.no_grad():
        ours, _ = m.vision.encode(pixels)
        want = stock(pixel_values=pixels, output_hidden_states=True).hidden_states[-1]
    assert torch.equal(ours, want)


def test_an_unknown_tower_attention_is_named():
    with pytest.raises(ValueError, match="vision attention must be one of sdpa, eager, got 'flash'"):
        tiny(vision_attention="flash")

"""The layer-by-layer LM runner: equal to transformers' forward, and in-LLM pruning (FastV, SparseVLM, PDrop, DART)."""

import copy

import numpy as np
import pytest
import torch
from transformers import DynamicCache, Qwen2Config, Qwen2ForCausalLM

from models import build_backend
from models.compat import cache_argument
from models.llm import LayerwiseLM, hidden_at
from pruners import build_pruner
from pruners.dart import dart_select
from pruners.dycoke import dycoke_kv_select


def continue_from(lm, h, pos, first):
    """The last position's logits of `lm`'s decoder layers `first`.. run on hidden states `h` `(1, L, C)`
    at positions `pos` `(1, L)`, causally, without a cache (the reference for a pruned prefill)."""
    n = h.shape[1]
    mask = torch.zeros(n, n).masked_fill_(~torch.ones(n, n, dtype=torch.bool).tril(), float("-inf"))[None, None]
    with torch.no_grad():
        for layer in lm.model.layers[first:]:
            h = layer(h, attention_mask=mask, position_ids=pos, position_embeddings=lm.model.rotary_emb(h, pos))
        return lm.lm_head(lm.model.norm(h[:, -1]))


def test_matches_transformers_forward_in_one_or_two_chunks(lm):
    emb = torch.randn(1, 30, 32)
    with torch.no_grad():
        want = lm(inputs_embeds=emb).logits[:, -1]
    run = LayerwiseLM(lm)
    torch.testing.assert_close(run.forward(emb, DynamicCache()), want, rtol=1e-5, atol=1e-5)
    run.reset()
    cache = DynamicCache()
    run.forward(emb[:, :17], cache)
    torch.testing.assert_close(run.forward(emb[:, 17:], cache), want, rtol=1e-5, atol=1e-5)


def test_fastv_equals_dropping_tokens_after_layer_k_minus_1(lm):
    emb = torch.randn(1, 40, 32)
    visual = torch.arange(5, 30)
    pruner = build_pruner("fastv", keep=6, agg_layer=2)
    run = LayerwiseLM(lm)
    cache = DynamicCache()
    got = run.forward(emb, cache, pruner, visual)
    with torch.no_grad():
        out = lm(inputs_embeds=emb, output_attentions=True, output_hidden_states=True)
    score = out.attentions[1][0, :, -1, visual].mean(0)  # layer K-1 = 1, last token, head mean
    keep = visual[torch.sort(score, descending=True, stable=True).indices[:6].sort().values]
    order = torch.cat([torch.arange(5), keep, torch.arange(30, 40)])
    want = continue_from(lm, out.hidden_states[2][:, order], order[None], 2)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert [cache.get_seq_length(i) for i in range(4)] == [40, 40, 21, 21]
    step = run.forward(torch.randn(1, 1, 32), cache, pruner)  # decode keeps original positions
    assert step.shape == (1, 50) and run.next_position == 41


@pytest.mark.parametrize("past", [0, 9])  # a second call of a window: the keys of this prefill only
def test_dart_equals_its_selection_on_layer_k_minus_1_keys_and_normed_states(lm, past):
    emb = torch.randn(1, past + 60, 32)
    visual = torch.arange(past + 5, past + 53)  # 48 visual tokens of 2 frames, then 7 text tokens
    pruner = build_pruner("dart", ratio=0.75, layer=1)  # budget 2 x 6 = 12: token_topk 1, 4 + 8 kept
    run = LayerwiseLM(lm)
    cache = DynamicCache()
    if past:
        run.forward(emb[:, :past], cache)
    got = run.forward(emb[:, past:], cache, pruner, visual - past, num_frames=2)
    with torch.no_grad():
        out = lm(inputs_embeds=emb, output_hidden_states=True, use_cache=True)
    h = out.hidden_states[2][:, past:]  # layer 1's output for this call
    keys = out.past_key_values.layers[1].keys[0, :, past:].transpose(0, 1).flatten(1)  # (L, H_kv * d), rotated
    kept = dart_select(lm.model.norm(h)[0], keys, 5, 48, 1) + 5
    order = torch.cat([torch.arange(5), kept, torch.arange(53, 60)])
    pos = order[None] + past  # kept tokens keep their positions
    ref = continue_from(lm, torch.cat([out.hidden_states[2][:, :past], h[:, order]], dim=1),
                        torch.cat([torch.arange(past)[None], pos], dim=1), 2)  # fmt: skip
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    assert kept.numel() == pruner.visual_counts(48, num_frames=2)[0] == 12
    assert [cache.get_seq_length(i) for i in range(4)] == [past + 60] * 2 + [past + 24] * 2


def test_dycoke_decode_steps_attend_to_the_visual_keys_their_previous_layers_attention_selects(lm):
    emb, steps = torch.randn(1, 40, 32), torch.randn(1, 2, 32)
    visual = torch.arange(5, 30)
    pruner = build_pruner("dycoke", ratio=0.9, kv_layer=2, kv_ratio=0.6, kv_threshold=1.0)
    seen, select = [], pruner.decode_select
    pruner.decode_select = lambda a: seen.append((a, select(a))) or seen[-1][1]
    run, cache = LayerwiseLM(lm), DynamicCache()
    run.forward(emb, cache, pruner, visual)  # prefill: every token (DyCoke's stage 1 is before the LLM)
    got = [run.forward(steps[:, i : i + 1], cache, pruner) for i in range(2)]
    with torch.no_grad():
        ref_cache = DynamicCache()
        lm(inputs_embeds=emb, past_key_values=ref_cache, use_cache=True)
        for i in range(2):
            full = copy.deepcopy(ref_cache)
            out = lm(inputs_embeds=steps[:, i : i + 1], past_key_values=full, output_attentions=True, use_cache=True)
            att = out.attentions[1][0, :, 0, visual].mean(dim=0)  # layer kv_layer - 1, over the prefill's visual keys
            torch.testing.assert_close(seen[i][0], att, rtol=1e-5, atol=1e-6)
            kept = dycoke_kv_select(att, None if i == 0 else seen[0][0], 0.6, 1.0)
            assert seen[i][1].tolist() == kept.tolist() and kept.numel() == 10
            drop = visual[~torch.isin(torch.arange(25), kept)]
            keep = torch.ones(ref_cache.get_seq_length(0), dtype=torch.bool)
            keep[drop] = False
            pruned = copy.deepcopy(ref_cache)
            for idx in (2, 3):  # the layers from kv_layer on see only the selected visual keys
                pruned.layers[idx].keys = pruned.layers[idx].keys[:, :, keep]
                pruned.layers[idx].values = pruned.layers[idx].values[:, :, keep]
            pos, h = torch.tensor([[40 + i]]), steps[:, i : i + 1]
            for layer in lm.model.layers:  # one query, no mask: each layer attends to all keys its cache holds
                kw = {cache_argument(type(layer)): pruned}
                h = layer(h, position_ids=pos, position_embeddings=lm.model.rotary_emb(h, pos), use_cache=True, **kw)
            want = lm.lm_head(lm.model.norm(h[:, -1]))
            torch.testing.assert_close(got[i], want, rtol=1e-5, atol=1e-5)
            ref_cache = full  # the cache keeps every entry
    assert [cache.get_seq_length(i) for i in range(4)] == [42] * 4


def test_sparsevlm_prunes_in_stages_and_decodes(lm):
    lm_big = lm
    emb = torch.randn(1, 3 + 2 * 49 + 8, 32)
    visual = torch.arange(3, 3 + 98)
    pruner = build_pruner("sparsevlm", ratio=0.8)
    pruner.llm_layers = (0, 1, 2)  # a 4-layer model: prune after its first three layers
    run = LayerwiseLM(lm_big)
    cache = DynamicCache()
    run.forward(emb, cache, pruner, visual, num_frames=2)
    lengths = [cache.get_seq_length(i) for i in range(4)]
    assert lengths[0] == emb.shape[1] and lengths[0] > lengths[1] > lengths[2] > lengths[3] > 11
    logits = run.forward(torch.randn(1, 1, 32), cache, pruner)
    assert torch.isfinite(logits).all() and [cache.get_seq_length(i) for i in range(4)] == [x + 1 for x in lengths]


@pytest.mark.parametrize(
    "name, kw",
    [
        ("fastv", {}),
        ("sparsevlm", {"layers": (0, 1, 2)}),
        ("sparsevlm", {"layers": (0, 1)}),
        ("pdrop", {"layers": (0, 1)}),
        ("dart", {}),
    ],
)
def test_backend_runs_in_llm_pruners(name, kw):
    m = build_backend(
        "streamvln", preset="tiny", window=8, max_new_tokens=3, pruner=build_pruner(name, ratio=0.9, **kw)
    )
    m.reset("go to the door.")
    rng = np.random.default_rng(0)
    acts = [m.act(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)) for _ in range(10)]
    assert all(a in range(4) for a in acts)
    n_prefill = m.win.cache.get_seq_length(0)
    assert m.win.cache.get_seq_length(len(m.llm.model.layers) - 1) < n_prefill  # later layers cache fewer tokens


def test_backend_rejects_layers_beyond_the_model():
    with pytest.raises(ValueError, match=r"LLM has 4 layers \(valid: 0..2\)"):
        build_backend("streamvln", preset="tiny", pruner=build_pruner("sparsevlm"))


def test_pdrop_ranks_by_the_next_layers_attention_and_renumbers(lm):
    """One stage after layer 1: the ranking is layer 2's attention over layer 1's output (what an
    unpruned forward's layer 2 computes), then layers 2-3 run on the kept tokens at positions 0..n-1."""
    emb = torch.randn(1, 40, 32)
    visual = torch.arange(5, 30)
    pruner = build_pruner("pdrop", keep=6, layers=[1])
    run = LayerwiseLM(lm)
    cache = DynamicCache()
    got = run.forward(emb, cache, pruner, visual)
    with torch.no_grad():
        out = lm(inputs_embeds=emb, output_attentions=True, output_hidden_states=True)
    score = out.attentions[2][0, :, -1, visual].mean(0)  # the next layer (2), last token, head mean
    keep = visual[torch.sort(score, descending=True, stable=True).indices[:6].sort().values]
    order = torch.cat([torch.arange(5), keep, torch.arange(30, 40)])
    want = continue_from(lm, out.hidden_states[2][:, order], torch.arange(len(order))[None], 2)  # renumbered
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert [cache.get_seq_length(i) for i in range(4)] == [40, 40, 21, 21]
    fastv_keep = visual[out.attentions[1][0, :, -1, visual].mean(0).sort(descending=True, stable=True).indices[:6]]
    assert set(keep.tolist()) != set(fastv_keep.tolist())  # this ranking is not FastV's (layer 1's own attention)


def test_pdrop_pyramid_in_stages_and_a_second_window_call(lm):
    from pruners.pdrop import pdrop_targets

    assert pdrop_targets(576, 72, 3) == (288, 144, 72)  # upstream's lambda = 0.5 over 3 stages
    assert pdrop_targets(576, 64, 3, (0.5, 0.25, 0.125)) == (288, 144, 72)  # upstream's shares, budget ignored
    assert pdrop_targets(98, 18, 2) == (42, 18) and pdrop_targets(10, 10, 2) == (10, 10)
    pruner = build_pruner("pdrop", ratio=0.8, layers=[0, 1, 2])  # 2 frames of 49: budget 2 * 9 = 18
    assert pruner.visual_counts(98, 2) == (55, 31, 18)
    emb = torch.randn(1, 3 + 98 + 8, 32)
    run = LayerwiseLM(lm)
    cache = DynamicCache()
    run.forward(emb, cache, pruner, torch.arange(3, 101), num_frames=2)
    assert [cache.get_seq_length(i) for i in range(4)] == [109, 11 + 55, 11 + 31, 11 + 18]
    again = run.forward(torch.randn(1, 20, 32), cache, pruner, torch.arange(2, 12), num_frames=1)  # cached keys
    assert torch.isfinite(again).all() and cache.get_seq_length(3) == 11 + 18 + (20 - 10) + 2  # keep_for(10) = 2
    with pytest.raises(ValueError, match="layers must be ascending"):
        build_pruner("pdrop", layers=[3, 1])
    with pytest.raises(ValueError, match=r"stage_ratios must hold one share in \(0, 1\] per layer"):
        build_pruner("pdrop", layers=[0, 1], stage_ratios=[0.5])
    with pytest.raises(ValueError, match="stage_ratios must not increase"):
        build_pruner("pdrop", layers=[0, 1], stage_ratios=[0.25, 0.5])


def test_pdrop_ranks_over_the_cached_keys_of_earlier_calls(lm):
    """A second call of a window: the next layer's softmax also covers the keys cached by the first
    call, as one unpruned forward over both calls computes it."""
    emb = torch.randn(1, 40, 32)
    visual = torch.arange(3, 15)  # of the second call: absolute positions 20..31
    pruner = build_pruner("pdrop", keep=4, layers=[1])
    kept, real = [], pruner.prune_in_llm

    def spy(*args):
        out = real(*args)
        kept.append(out.keep)
        return out

    pruner.prune_in_llm = spy
    run = LayerwiseLM(lm)
    cache = DynamicCache()
    run.forward(emb[:, :17], cache)
    run.forward(emb[:, 17:], cache, pruner, visual)
    with torch.no_grad():
        out = lm(inputs_embeds=emb, output_attentions=True, output_hidden_states=True)
    score = out.attentions[2][0, :, -1, 17 + visual].mean(0)
    assert kept[0][0].tolist() == torch.sort(score, descending=True, stable=True).indices[:4].sort().values.tolist()
    cache = DynamicCache()
    run.reset()
    run.forward(emb[:, :17], cache)
    rows = torch.arange(10, 23)  # the text after the visual tokens
    with torch.no_grad():
        probs = run._next_attention(1, out.hidden_states[2][:, 17:], cache, 17 + torch.arange(23)[None], rows, False)
    torch.testing.assert_close(probs, out.attentions[2][:, :, 17 + rows, 17:], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("impl", ["sdpa", "eager"])
def test_hidden_at_gives_the_full_forwards_rows_and_gradients(impl):
    """The last layer at some rows only (training): transformers' own forward at those rows, in
    float64, with the same gradients for the inputs and every layer's parameters; duplicate rows allowed."""
    torch.manual_seed(3)
    cfg = Qwen2Config(
        vocab_size=50, hidden_size=32, intermediate_size=48, num_hidden_layers=3, num_attention_heads=4,
        num_key_value_heads=2, attn_implementation=impl,
    )  # fmt: skip
    lm = Qwen2ForCausalLM(cfg).double().train()
    x = torch.randn(3, 13, 32, dtype=torch.float64, requires_grad=True)  # (B, L, C)
    pos = torch.stack([torch.arange(13) + 5 * i for i in range(3)])
    rows = torch.tensor([[0, 4, 12], [3, 3, 3], [9, 10, 11]])  # (B, P)
    full = lm.model(inputs_embeds=x, position_ids=pos).last_hidden_state
    ref = full.gather(1, rows[..., None].expand(-1, -1, 32))
    got = hidden_at(lm, x, pos, rows)
    tol = 1e-12 if impl == "sdpa" else 1e-6  # transformers' eager softmax runs in float32
    torch.testing.assert_close(got, ref, rtol=0, atol=tol)
    weights = torch.randn_like(ref)
    params = [x, *lm.model.layers.parameters(), lm.model.norm.weight, lm.model.layers[-1].mlp.down_proj.weight]
    want = torch.autograd.grad((ref * weights).sum(), params)
    grads = torch.autograd.grad((got * weights).sum(), params)
    for w, g in zip(want, grads):  # Qwen2's RMSNorm runs in float32: duplicate rows sum its rounding
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6)
    assert want[-1].abs().max() > 0.01  # the last layer's MLP gets a gradient: the check can fail


def test_hidden_at_rejects_sliding_window_attention():
    cfg = Qwen2Config(
        vocab_size=50, hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, use_sliding_window=True, sliding_window=4, max_window_layers=0,
    )  # fmt: skip
    lm = Qwen2ForCausalLM(cfg)
    with pytest.raises(ValueError, match="hidden_at needs full causal attention, got sliding_window=4"):
        hidden_at(lm, torch.zeros(1, 6, 32), torch.arange(6)[None], torch.tensor([[5]]))

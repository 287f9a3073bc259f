"""The in-LLM stages of the two-stage methods (PruneVid, HoliTom, MustDrop) through the layer runner, against
transformers' own decoder layers run on the sequences each stage leaves, caches included."""

import copy

import numpy as np
import pytest
import torch
from transformers import DynamicCache

from models import build_backend
from models.compat import cache_argument
from models.llm import LayerwiseLM
from pruners import build_pruner
from pruners.holitom import holitom_llm_merge
from pruners.mustdrop import mustdrop_prefill_select
from pruners.prunevid import prunevid_llm_select

PREFIX, VISUAL, TEXT = 5, 48, 7  # 5 prompt tokens, 48 visual tokens, 7 text tokens: 60


def run_layers(lm, h, pos, layers, cache, attentions=None):
    """transformers' decoder `layers` on `h` `(1, L, C)` at `pos` `(1, L)`, causally after what `cache`
    holds (appending to it); each layer's attention probabilities `(H, L, S)` go to `attentions`."""
    past = cache.get_seq_length(layers[0])
    n = h.shape[1]
    allowed = torch.arange(past + n)[None, :] <= (past + torch.arange(n))[:, None]
    mask = torch.zeros(n, past + n).masked_fill_(~allowed, float("-inf"))[None, None]
    with torch.no_grad():
        for i in layers:
            layer = lm.model.layers[i]
            hook = layer.self_attn.register_forward_hook(
                lambda mod, args, out: attentions.__setitem__(i, out[1][0]) if attentions is not None else None
            )
            kw = {cache_argument(type(layer)): cache}
            h = layer(h, attention_mask=mask, position_ids=pos, position_embeddings=lm.model.rotary_emb(h, pos),
                      use_cache=True, **kw)  # fmt: skip
            hook.remove()
    return h


def logits(lm, h):
    with torch.no_grad():
        return lm.lm_head(lm.model.norm(h[:, -1]))


def decode_step(lm, step, cache, pos):
    """One decode token at `pos` `(1, 1)` through transformers' layers over `cache` (no mask: all keys)."""
    h = step
    with torch.no_grad():
        for layer in lm.model.layers:
            kw = {cache_argument(type(layer)): cache}
            h = layer(h, position_ids=pos, position_embeddings=lm.model.rotary_emb(h, pos), use_cache=True, **kw)
    return logits(lm, h)


def crop(cache, layers, keep):
    for i in layers:
        cache.layers[i].keys, cache.layers[i].values = (
            cache.layers[i].keys[:, :, keep],
            cache.layers[i].values[:, :, keep],
        )


def prefill(lm, emb, pruner, visual):
    run, cache = LayerwiseLM(lm), DynamicCache()
    return run, cache, run.forward(emb, cache, pruner, visual)


@pytest.mark.parametrize("past", [0, 9])  # a later call of a window: the earlier entries stay in every cache
def test_prunevid_keeps_each_parts_most_attended_tokens_on_unmasked_pre_rope_attention_and_crops_caches(lm, past):
    torch.manual_seed(1)
    first, emb, step = torch.randn(1, past, 32), torch.randn(1, PREFIX + VISUAL + TEXT, 32), torch.randn(1, 1, 32)
    visual = torch.arange(PREFIX, PREFIX + VISUAL)
    pruner = build_pruner("prunevid", ratio=0.8, llm_layer=1, alpha=0.5)
    order = torch.randperm(VISUAL)  # the LLM's p-th visual token sits at upstream place order[p]
    segments = torch.tensor([[2, 8, 16], [1, 4, 20]])  # (W, static, dynamic): 8 + 16 + 4 + 20 = 48
    pruner.layout = (order, segments)
    run, cache = LayerwiseLM(lm), DynamicCache()
    if past:
        run.forward(first, cache)
    got = run.forward(emb, cache, pruner, visual)

    ref = DynamicCache()
    if past:
        run_layers(lm, first, torch.arange(past)[None], [0, 1, 2, 3], ref)
    pos = past + torch.arange(60)[None]
    h1 = run_layers(lm, emb, pos, [0], ref)
    layer = lm.model.layers[1]
    x = layer.input_layernorm(h1)[0]  # (L, C) this call's tokens only
    q = layer.self_attn.q_proj(x).view(60, 4, 8).permute(1, 0, 2)  # (H, L, d) pre-RoPE
    k = layer.self_attn.k_proj(x).view(60, 2, 8).permute(1, 0, 2).repeat_interleave(2, dim=0)
    probs = (torch.einsum("hqd,hkd->hqk", q, k) / 8**0.5).softmax(dim=-1)  # no causal mask
    text_rows = probs[:, PREFIX + VISUAL :, visual]  # (H, T, V) in the LLM's order
    upstream = torch.zeros_like(text_rows)
    for p in range(VISUAL):
        upstream[..., order[p]] = text_rows[..., p]
    picked = prunevid_llm_select(upstream, segments, 0.5).tolist()
    keep = torch.tensor(sorted(p for p in range(VISUAL) if int(order[p]) in picked))
    assert keep.numel() == 4 + 8 + 2 + 10 and pruner.visual_counts(VISUAL) == (24,)
    seq = torch.cat([torch.arange(PREFIX), PREFIX + keep, torch.arange(PREFIX + VISUAL, 60)])
    h2 = run_layers(lm, h1, pos, [1], ref)[:, seq]
    crop(ref, [0, 1], torch.cat([torch.arange(past), past + seq]))  # layers 0..llm_layer keep the selected tokens too
    want = logits(lm, run_layers(lm, h2, pos[:, seq], [2, 3], ref))  # kept tokens keep their positions
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert [cache.get_seq_length(i) for i in range(4)] == [past + 36] * 4
    torch.testing.assert_close(run.forward(step, cache, pruner), decode_step(lm, step, ref, torch.tensor([[past + 60]])),
                               rtol=1e-5, atol=1e-5)  # fmt: skip


def test_holitom_merges_the_least_attended_tokens_into_the_kept_after_its_layer(lm):
    torch.manual_seed(2)
    emb, step = torch.randn(1, PREFIX + VISUAL + TEXT, 32), torch.randn(1, 1, 32)
    visual = torch.arange(PREFIX, PREFIX + VISUAL)
    pruner = build_pruner("holitom", ratio=0.8, llm_layer=1, r=0.75)
    run, cache, got = prefill(lm, emb, pruner, visual)

    ref, att = DynamicCache(), {}
    h = run_layers(lm, emb, torch.arange(60)[None], [0, 1], ref, att)
    last = att[1][:, -1, visual].mean(dim=0)  # layer 1, the last prompt token, head mean
    kept, merged = holitom_llm_merge(h[0, visual], last, 0.75)
    assert kept.numel() == 12 and pruner.visual_counts(VISUAL) == (12,)
    seq = torch.cat([torch.arange(PREFIX), PREFIX + kept, torch.arange(PREFIX + VISUAL, 60)])
    h = h[:, seq].clone()
    h[0, PREFIX : PREFIX + 12] = merged
    want = logits(lm, run_layers(lm, h, seq[None], [2, 3], ref))  # earlier layers' caches keep every token
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert [cache.get_seq_length(i) for i in range(4)] == [60, 60, 24, 24]
    torch.testing.assert_close(run.forward(step, cache, pruner), decode_step(lm, step, ref, torch.tensor([[60]])),
                               rtol=1e-5, atol=1e-5)  # fmt: skip


def test_mustdrop_filters_in_stages_keeps_its_key_set_renumbers_and_crops_the_cache_from_its_first_layer(lm):
    lm = copy.deepcopy(lm)
    for layer in lm.model.layers:  # sharper attention than the random init's near-uniform one, so both stages drop
        layer.self_attn.q_proj.weight.data *= 6
        layer.self_attn.k_proj.weight.data *= 6
    torch.manual_seed(3)
    emb, step = torch.randn(1, PREFIX + VISUAL + TEXT, 32), torch.randn(1, 1, 32)
    visual = torch.arange(PREFIX, PREFIX + VISUAL)
    pruner = build_pruner("mustdrop", ratio=0.8, llm_layers=[0, 2])
    key = torch.tensor([3, 17, 40])
    pruner.key, pruner.prefill_thresholds = key.clone(), (0.5, 0.02)
    run, cache, got = prefill(lm, emb, pruner, visual)

    ref, att = DynamicCache(), {}
    h = run_layers(lm, emb, torch.arange(60)[None], [0], ref, att)
    kept0, key0 = mustdrop_prefill_select(att[0][:, PREFIX + VISUAL :, visual], key, 0.5, 0.02)
    seq0 = torch.cat([torch.arange(PREFIX), PREFIX + kept0, torch.arange(PREFIX + VISUAL, 60)])
    v1 = kept0.numel()
    assert 3 <= v1 < VISUAL and torch.equal(kept0[key0], key)
    h = run_layers(lm, h[:, seq0], torch.arange(seq0.numel())[None], [1, 2], ref, att)  # renumbered positions
    kept1, key1 = mustdrop_prefill_select(att[2][:, PREFIX + v1 :, PREFIX : PREFIX + v1], key0, 0.5, 0.02)
    seq1 = torch.cat([torch.arange(PREFIX), PREFIX + kept1, torch.arange(PREFIX + v1, PREFIX + v1 + TEXT)])
    assert kept1.numel() < v1 and torch.equal(kept0[kept1][key1], key)
    assert pruner.visual_counts(VISUAL) == (v1, kept1.numel())
    crop(ref, [0], seq0[seq1])  # after the last layer: layers from the first on keep the survivors
    crop(ref, [1, 2], seq1)
    want = logits(lm, run_layers(lm, h[:, seq1], torch.arange(seq1.numel())[None], [3], ref))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    n = seq1.numel()
    assert [cache.get_seq_length(i) for i in range(4)] == [n] * 4
    torch.testing.assert_close(run.forward(step, cache, pruner), decode_step(lm, step, ref, torch.tensor([[n]])),
                               rtol=1e-5, atol=1e-5)  # fmt: skip


def test_in_llm_stages_need_their_pre_llm_selection(lm):
    emb, visual = torch.randn(1, 60, 32), torch.arange(PREFIX, PREFIX + VISUAL)
    with pytest.raises(ValueError, match="prunevid's in-LLM stage needs its pre-LLM selection of this call's 48"):
        prefill(lm, emb, build_pruner("prunevid", llm_layer=1), visual)
    with pytest.raises(ValueError, match="mustdrop's prefill stage needs the key set"):
        prefill(lm, emb, build_pruner("mustdrop", llm_layers=[0]), visual)
    with pytest.raises(ValueError, match="run a prefill with 10 visual tokens first"):
        build_pruner("holitom").visual_counts(10)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, kw", [("prunevid", {"llm_layer": 1}), ("holitom", {"llm_layer": 1}), ("mustdrop", {"llm_layers": [0, 1]})]
)
@pytest.mark.parametrize("backend", ["streamvln", "navila"])
def test_backends_run_both_stages(name, kw, backend):
    pruner = build_pruner(name, ratio=0.8, **kw)
    m = build_backend(backend, preset="tiny", max_new_tokens=3, pruner=pruner)
    m.reset("go to the door.")
    rng = np.random.default_rng(0)
    acts = [m.act(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)) for _ in range(6)]
    assert all(a in range(4) for a in acts) and pruner.measured
    for visual_in, counts in pruner.measured.items():  # the in-LLM stage keeps fewer than the pre-LLM stage handed it
        assert len(counts) == len(pruner.llm_layers) and all(0 < c <= visual_in for c in counts)
    if name != "mustdrop":  # its thresholds keep every token of the tiny random model
        assert any(counts[-1] < visual_in for visual_in, counts in pruner.measured.items())


def test_a_stage_beyond_the_model_names_its_setting_and_none_turns_it_off():
    assert [
        build_pruner(n, **{s: None}).llm_layers for n, s in [("prunevid", "llm_layer"), ("mustdrop", "llm_layers")]
    ] == [(), ()]
    with pytest.raises(ValueError, match=r"LLM has 4 layers \(valid: 0..2\); set pruner.llm_layer for this model"):
        build_backend("streamvln", preset="tiny", pruner=build_pruner("prunevid", llm_layer=10))

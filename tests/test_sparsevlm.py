"""SparseVLM pieces against float64 references and the upstream v1.5 schedule."""

import numpy as np
import pytest
import references as ref
import torch

from pruners import build_pruner
from pruners.sparsevlm import (
    SCHEDULE_V15,
    cluster_and_merge,
    keep_schedule,
    rater_mask,
    recycle_tokens,
    select_raters,
    sparsevlm_stage,
    visual_relevance,
)


def rand(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


def test_select_raters_matches_reference(gen):
    v, t = rand(gen, 196, 32), rand(gen, 40, 32)
    got = select_raters(v, t)
    assert got.tolist() == ref.raters(v.numpy(), t.numpy())
    assert 0 < len(got) < 40
    assert torch.equal(rater_mask(v[None], t[None])[0].nonzero().squeeze(-1), got)
    with pytest.raises(ValueError, match="one sample"):
        select_raters(v.expand(2, -1, -1), t.expand(2, -1, -1))


def test_visual_relevance_matches_reference(gen):
    attn = torch.rand(4, 12, 50, generator=gen, dtype=torch.float64)
    raters = torch.tensor([1, 3, 4, 10])
    got = visual_relevance(attn, raters)
    np.testing.assert_allclose(got.numpy(), ref.relevance(attn.numpy(), [1, 3, 4, 10]), atol=1e-15)
    mask = torch.zeros(12, dtype=torch.bool)
    mask[raters] = True
    np.testing.assert_allclose(visual_relevance(attn, mask).numpy(), got.numpy(), atol=1e-15)
    with pytest.raises(ValueError, match="raters must lie"):
        visual_relevance(attn, torch.tensor([12]))


def test_keep_schedule_reproduces_v15_and_scales():
    for budget, stages in SCHEDULE_V15.items():
        assert keep_schedule(576, budget) == stages
    assert keep_schedule(1152, 384) == (600, 400, 220)
    s = keep_schedule(729, 72)
    assert all(1 <= x <= 729 for x in s) and s[0] > s[1] > s[2]
    with pytest.raises(ValueError, match="keep"):
        keep_schedule(576, 0)


@pytest.mark.parametrize("p, c", [(30, 4), (12, 1), (8, 8)])
def test_cluster_and_merge_matches_reference(gen, p, c):
    x = rand(gen, p, 6)
    np.testing.assert_allclose(cluster_and_merge(x, c).numpy(), ref.cluster_and_merge(x.numpy(), c), atol=1e-12)


def test_cluster_and_merge_duplicates_deterministic():
    x = torch.cat([torch.eye(3, dtype=torch.float64)] * 3)
    a, b = cluster_and_merge(x, 3), cluster_and_merge(x, 3)
    assert torch.equal(a, b)
    np.testing.assert_allclose(a.numpy(), ref.cluster_and_merge(x.numpy(), 3), atol=1e-12)


def test_recycle_and_stage(gen):
    h, rel = rand(gen, 2, 100, 8), torch.rand(2, 100, generator=gen, dtype=torch.float64)
    keep, extra = sparsevlm_stage(rel, h, 30)
    assert keep.shape == (2, 30) and torch.equal(keep, keep.sort(-1).values)
    assert set(keep[0].tolist()) == set(ref.order_desc(rel[0].tolist())[:30])
    # 70 pruned -> int(0.3 * 70) + 1 = 22 recycled -> int(22 / 10) + 1 = 3 clusters
    assert extra.shape == (2, 3, 8)
    pruned = ref.order_desc(rel[1].tolist())[30:]
    chosen = [pruned[i] for i in ref.order_desc(rel[1, pruned].tolist())[:22]]
    np.testing.assert_allclose(extra[1].numpy(), ref.cluster_and_merge(h[1, chosen].numpy(), 3), atol=1e-12)
    assert recycle_tokens(h[:, :5], rel[:, :5]).shape == (2, 1, 8)
    assert sparsevlm_stage(rel, h, 100)[1] is None


def test_pruner_in_llm_flow(gen):
    p = build_pruner("sparsevlm", ratio=0.9)
    assert p.llm_layers == (2, 6, 15) and p.renumber_positions
    # 5 prefix tokens, a 36-token frame, 3 text tokens, a 36-token frame, 9 text tokens
    emb = rand(gen, 1, 5 + 36 + 3 + 36 + 9, 16)
    vis = torch.cat([torch.arange(5, 41), torch.arange(44, 80)])
    p.prepare_llm(emb, vis, num_frames=2)
    assert p.budget == 2 * 3 and p.raters.shape == (1, 9)
    length = emb.shape[1]
    for layer in p.llm_layers:
        attn = torch.rand(1, 2, 9, length, generator=gen, dtype=torch.float64).softmax(-1)
        out = p.prune_in_llm(layer, attn, rand(gen, 1, length, 16), vis)
        assert len(set(out.keep[0].tolist())) == out.keep.shape[1] <= vis.numel() - 1
        n = out.keep.shape[1] + (0 if out.extra is None else out.extra.shape[1])
        vis = torch.arange(5, 5 + n)  # the backend re-packs the kept and recycled tokens
        length = 5 + n + 9
    with pytest.raises(ValueError, match="layers"):
        p.prune_in_llm(3, attn, rand(gen, 1, length, 16), vis)
    with pytest.raises(ValueError, match="text tokens after"):
        p.prepare_llm(emb[:, :80], torch.arange(5, 80), num_frames=1)


@pytest.mark.parametrize("layers", [(1,), (0, 1)])
def test_fewer_stages_for_a_shallow_lm_keep_the_schedules_first_counts(gen, layers):
    p = build_pruner("sparsevlm", ratio=0.9, layers=list(layers))
    assert p.llm_layers == layers
    emb = rand(gen, 1, 4 + 64 + 6, 16)  # 4 prefix tokens, one 8x8 frame, 6 text tokens
    vis = torch.arange(4, 68)
    p.prepare_llm(emb, vis, num_frames=1)
    full = keep_schedule(64, p.budget)
    assert p.budget == 6 and full == (6, 3, 2) and p.schedule == full[: len(layers)]
    counts, v = [], 64
    for i, layer in enumerate(layers):
        length = 4 + v + 6
        attn = torch.rand(1, 2, 6, length, generator=gen, dtype=torch.float64).softmax(-1)
        out = p.prune_in_llm(layer, attn, rand(gen, 1, length, 16), vis)
        assert out.keep.shape[1] == min(full[i], v - 1)
        v = out.keep.shape[1] + (0 if out.extra is None else out.extra.shape[1])
        counts.append(v)
        vis = torch.arange(4, 4 + v)
    assert p.visual_counts(64) == tuple(counts)


@pytest.mark.parametrize("layers", [[], [0, 1, 2, 3], [1, 0], [2, 2], [-1, 3]])
def test_layers_must_be_one_to_three_ascending_indices(layers):
    with pytest.raises(ValueError, match=r"layers must be 1 to 3 ascending decoder layer indices >= 0"):
        build_pruner("sparsevlm", layers=layers)


def test_renumber_false_keeps_the_kept_tokens_positions_in_the_lm():
    from transformers import Qwen2Config, Qwen2ForCausalLM
    from transformers.cache_utils import DynamicCache

    from models.llm import LayerwiseLM

    torch.manual_seed(0)
    cfg = Qwen2Config(
        vocab_size=50, hidden_size=32, intermediate_size=64, num_hidden_layers=3, num_attention_heads=4,
        num_key_value_heads=2, attn_implementation="eager",
    )  # fmt: skip
    lm = Qwen2ForCausalLM(cfg).eval()
    emb, visual = torch.randn(1, 3 + 64 + 6, 32), torch.arange(3, 67)
    seen = []
    for layer in lm.model.layers:
        layer.register_forward_hook(lambda m, a, kw, out: seen.append(kw["position_ids"][0].tolist()), with_kwargs=True)
    for renumber in (True, False):
        seen.clear()
        pruner = build_pruner("sparsevlm", ratio=0.9, layers=[0, 1], renumber=renumber, recycle=False)
        assert pruner.renumber_positions is renumber
        LayerwiseLM(lm).forward(emb, DynamicCache(), pruner, visual)
        n1, n2 = len(seen[1]), len(seen[2])
        assert (n1, n2) == (3 + 6 + 6, 3 + 3 + 6) and seen[0] == list(range(73))
        if renumber:
            assert seen[1] == list(range(n1)) and seen[2] == list(range(n2))
        else:  # the prefix, the kept visual tokens at their own positions, the text at 67..72
            assert seen[1][:3] == [0, 1, 2] and seen[1][-6:] == list(range(67, 73))
            assert set(seen[2]) < set(seen[1]) and seen[2] == sorted(seen[2])

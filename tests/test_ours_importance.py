"""The `importance` option of the `ours` pruner (global_cosine / attention / pooler) against float64 references."""

import numpy as np
import pytest
import references as ref
import torch

from pruners import TokenBatch, build_pruner
from pruners.ours import (
    IMPORTANCES,
    OursDiversityOnly,
    OursPruner,
    a_mmr_select,
    attention_importance,
    base_importance,
    query_guided_importance,
)

B, T, N, D = 2, 3, 36, 8


def rand(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


def batch(gen, history=True, attention=True, history_attention=True):
    f = rand(gen, B, N, D)
    kw = {"attention": torch.rand(B, N, generator=gen, dtype=torch.float64) if attention else None}
    if history:
        kw["history"] = rand(gen, B, T, N, D)
        if history_attention:
            kw["history_attention"] = torch.rand(B, T, N, generator=gen, dtype=torch.float64)
    return TokenBatch(f, **kw)


def minmax(a, eps=1e-6):
    return (a - a.min()) / (a.max() - a.min() + eps)


def reference(tb: TokenBatch, k: int, importance: str, history_budget: str, alpha: float = 0.5) -> tuple:
    """One sample at a time in numpy: Eq. 1 (or min-max attention), A-MMR, Eqs. 3-4, A-MMR on history."""
    cur_out, hist_out = [], []
    for b in range(tb.features.shape[0]):
        f = tb.features[b].numpy()

        def imp(feats, g, att):
            return minmax(att) if importance == "attention" else ref.base_importance(feats, g)

        cur = sorted(ref.a_mmr(f, imp(f, tb.global_token[b].numpy(), _np(tb.attention, b)), k))
        cur_out.append(cur)
        if tb.history is None:
            continue
        h = tb.history[b].numpy()
        weights = [
            ref.query_guided(
                h[t], imp(h[t], tb.history_global[b, t].numpy(), _np(tb.history_attention, b, t)), f[cur], alpha
            )
            for t in range(h.shape[0])
        ]
        if history_budget == "pooled":
            picks = ref.a_mmr(h.reshape(-1, h.shape[-1]), np.concatenate(weights), k * h.shape[0])
        else:
            picks = [t * h.shape[1] + i for t in range(h.shape[0]) for i in ref.a_mmr(h[t], weights[t], k)]
        hist_out.append(sorted(picks))
    return cur_out, (hist_out or None)


def _np(x, *idx):
    return None if x is None else x[idx].numpy()


def picks(sel):
    return sel.current.tolist(), None if sel.history is None else sel.history.tolist()


@pytest.mark.parametrize("history_budget", ["pooled", "per_frame"])
@pytest.mark.parametrize("importance", ["global_cosine", "attention"])
@pytest.mark.parametrize("k", [1, 5])
def test_matches_float64_reference(gen, importance, history_budget, k):
    tb = batch(gen)
    p = build_pruner("ours", importance=importance, keep=k, history_budget=history_budget)
    assert picks(p.select(tb)) == reference(tb, k, importance, history_budget)


def test_without_history_matches_reference(gen):
    tb = batch(gen, history=False)
    p = build_pruner("ours", importance="attention", keep=7)
    assert picks(p.select(tb)) == reference(tb, 7, "attention", "pooled")


@pytest.mark.parametrize("history_budget", ["pooled", "per_frame"])
def test_default_is_global_cosine_and_unchanged(gen, history_budget):
    tb = batch(gen)
    tb32 = TokenBatch(tb.features.float(), history=tb.history.float())
    default = build_pruner("ours", keep=6, history_budget=history_budget)
    assert default.importance == "global_cosine" and default.requires == () and not default.needs_pooler
    explicit = build_pruner("ours", importance="global_cosine", keep=6, history_budget=history_budget)
    assert picks(default.select(tb)) == picks(explicit.select(tb)) == reference(tb, 6, "global_cosine", history_budget)
    # the pre-option code path, spelled out with the pure functions, on float32 inputs: identical picks
    f, h = tb32.features, tb32.history
    cur = a_mmr_select(f, base_importance(f, tb32.global_token), 6).sort(-1).values
    w = base_importance(h, tb32.history_global).reshape(B, T * N)
    w = query_guided_importance(h.reshape(B, T * N, D), w, torch.gather(f, 1, cur[..., None].expand(-1, -1, D)))
    if history_budget == "pooled":
        hist = a_mmr_select(h.reshape(B, T * N, D), w, 6 * T)
    else:
        hist = a_mmr_select(h, w.reshape(B, T, N), 6) + torch.arange(T)[:, None] * N
    got = default.select(tb32)
    assert torch.equal(got.current, cur) and torch.equal(got.history, hist.reshape(B, -1).sort(-1).values)


def test_attention_variant_differs_from_default(gen):
    tb = batch(gen)
    a = build_pruner("ours", importance="attention", keep=6).select(tb)
    g = build_pruner("ours", keep=6).select(tb)
    assert not torch.equal(a.current, g.current) and not torch.equal(a.history, g.history)


def test_attention_importance_is_eq1_min_max(gen):
    att = torch.rand(B, T, N, generator=gen, dtype=torch.float64)
    got = attention_importance(att)
    for b in range(B):
        for t in range(T):
            np.testing.assert_allclose(got[b, t].numpy(), minmax(att[b, t].numpy()), rtol=0, atol=1e-15)
    assert attention_importance(att.half()).dtype == torch.float32
    assert torch.equal(attention_importance(torch.full((5,), 0.3)), torch.zeros(5))  # constant: 0, not NaN


def test_ties_go_to_lowest_index():
    # one-hot features (cosines exactly 0 or 1) and attention with repeated levels
    f = torch.eye(N, dtype=torch.float64)[None]
    levels = torch.tensor([0.2, 0.5, 0.5, 0.1] * (N // 4), dtype=torch.float64)[None]
    tb = TokenBatch(f, attention=levels)
    got = build_pruner("ours", importance="attention", keep=5).select(tb).current[0].tolist()
    assert got == sorted(ref.a_mmr(f[0].numpy(), minmax(levels[0].numpy()), 5)) == [1, 2, 5, 6, 9]
    flat = TokenBatch(f, attention=torch.full((1, N), 0.7, dtype=torch.float64))  # all importances 0
    assert build_pruner("ours", importance="attention", keep=4).select(flat).current[0].tolist() == [0, 1, 2, 3]


def test_k_equal_n_keeps_everything(gen):
    tb = batch(gen)
    sel = build_pruner("ours", importance="attention", keep=N).select(tb)
    assert sel.current.tolist() == [list(range(N))] * B and sel.history.tolist() == [list(range(T * N))] * B


def test_missing_attention_raises(gen):
    p = build_pruner("ours", importance="attention", keep=4)
    with pytest.raises(ValueError, match=r"needs TokenBatch fields \['attention'\]"):
        p.select(batch(gen, attention=False))
    with pytest.raises(ValueError, match=r"needs TokenBatch fields \['history_attention'\]"):
        p.select(batch(gen, history_attention=False))
    with pytest.raises(ValueError, match="needs attention"):
        p.signal(rand(gen, N, D), rand(gen, D), None)


def test_requires_is_per_instance():
    a = build_pruner("ours", importance="attention")
    assert "attention" in a.requires
    assert OursPruner.requires == () and build_pruner("ours").requires == ()
    assert build_pruner("ours_semantics_only", importance="attention").requires == ("attention",)


def test_pooler_is_eq1_with_the_given_global_token(gen):
    tb = batch(gen)
    pooled = TokenBatch(
        tb.features, global_token=rand(gen, B, D), history=tb.history, history_global=rand(gen, B, T, D)
    )
    p = build_pruner("ours", importance="pooler", keep=5)
    assert p.needs_pooler and not OursPruner.needs_pooler and p.requires == ()
    assert picks(p.select(pooled)) == reference(pooled, 5, "pooler", "pooled")
    assert picks(p.select(pooled)) == picks(build_pruner("ours", keep=5).select(pooled))


def test_bad_importance_lists_valid_names():
    assert IMPORTANCES == ("global_cosine", "attention", "pooler")
    with pytest.raises(ValueError, match="global_cosine, attention, pooler; got 'uniform'"):
        build_pruner("ours", importance="uniform")


def test_diversity_only_ablation_unchanged(gen):
    tb = batch(gen)
    p = build_pruner("ours_diversity_only", keep=6)
    assert p.requires == () and not p.needs_pooler and OursDiversityOnly.uniform_importance
    sel = p.select(tb)
    ones = torch.ones(B, N, dtype=torch.float64)
    assert torch.equal(sel.current, a_mmr_select(tb.features, ones, 6).sort(-1).values)
    hist = a_mmr_select(tb.history.reshape(B, T * N, D), ones.repeat(1, T), 6 * T).sort(-1).values
    assert torch.equal(sel.history, hist)
    with pytest.raises(ValueError, match="does not apply"):
        build_pruner("ours_diversity_only", importance="attention")

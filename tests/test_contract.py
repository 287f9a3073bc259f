"""Contracts every registered pruner keeps (parametrised over the registry, timm-style)."""

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from eval.loop import pruner_settings
from pruners import (
    ClipPruner,
    LLMPruner,
    Selection,
    TokenBatch,
    build_pruner,
    keep_count,
    list_pruners,
    merge_into_kept,
    register_pruner,
)

CONF = Path(__file__).resolve().parents[1] / "conf" / "pruner"
FRAME_PRUNERS = [
    n for n in list_pruners() if n != "none" and not issubclass(type(build_pruner(n)), (LLMPruner, ClipPruner))
]
CLIP_PRUNERS = [n for n in list_pruners() if issubclass(type(build_pruner(n)), ClipPruner)]
LLM_PRUNERS = [n for n in list_pruners() if issubclass(type(build_pruner(n)), LLMPruner)]


def make_batch(gen, b=2, t=3, n=49, d=16, dtype=torch.float64):
    f = torch.randn(b, n, d, generator=gen, dtype=dtype)
    h = torch.randn(b, t, n, d, generator=gen, dtype=dtype)
    return TokenBatch(
        f,
        attention=torch.rand(b, n, generator=gen, dtype=dtype),
        history=h,
        history_attention=torch.rand(b, t, n, generator=gen, dtype=dtype),
        text=torch.randn(b, 4, d, generator=gen, dtype=dtype),
        grid=(7, 7),
    )


def from_conf(name, **overrides):
    return build_pruner(name, **{**pruner_settings(name), **overrides})


def test_registry_matches_config_files():
    assert set(list_pruners()) == {p.stem for p in CONF.glob("*.yaml")}
    for name in list_pruners():
        assert OmegaConf.load(CONF / f"{name}.yaml").name == name
        assert from_conf(name).name == name


def test_unknown_and_duplicate_names():
    with pytest.raises(KeyError, match="valid names: cdpruner, dart, divprune"):
        build_pruner("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_pruner("ours")(type("X", (), {}))


@pytest.mark.parametrize("name", FRAME_PRUNERS)
def test_current_frame_selection_with_and_without_history(gen, name):
    """The first call of an episode has no memory frames: the current frame's selection (and its
    merged tokens, for merging pruners) is the one the same frame gets with history."""
    batch = make_batch(gen)
    alone = TokenBatch(batch.features, attention=batch.attention, text=batch.text, grid=(7, 7))
    p = from_conf(name, ratio=0.8)
    with_history, first = p.select(batch), p.select(alone)
    assert first.history is None and first.history_tokens is None
    cur, hist = first.gather(alone)
    assert hist is None and cur.shape == (2, keep_count(49, 0.8), 16)
    assert torch.equal(first.current, with_history.current)
    torch.testing.assert_close(cur, with_history.gather(batch)[0])
    if name in ("ours_merge", "visionzip", "tome"):  # merged tokens replace the kept features
        assert first.current_tokens is not None and with_history.current_tokens is not None
    if name == "ours_merge":
        torch.testing.assert_close(cur, merge_into_kept(batch.features, first.current))


@pytest.mark.parametrize("name", FRAME_PRUNERS)
@pytest.mark.parametrize("budget", ["pooled", "per_frame"])
def test_exactly_k_unique_valid_indices(gen, name, budget):
    batch = make_batch(gen)
    p = from_conf(name, ratio=0.8, history_budget=budget)
    sel = p.select(batch)
    k = keep_count(49, 0.8)
    assert sel.current.shape == (2, k) and sel.history.shape == (2, 3 * k)
    for row in sel.current:
        assert len(set(row.tolist())) == k and 0 <= int(row.min()) and int(row.max()) < 49
        assert torch.equal(row, row.sort().values)
    for row in sel.history:
        assert len(set(row.tolist())) == 3 * k and int(row.max()) < 3 * 49
        if budget == "per_frame":
            assert (torch.bincount(row // 49, minlength=3) == k).all()
    cur, hist = sel.gather(batch)
    assert cur.shape == (2, k, 16) and hist.shape == (2, 3 * k, 16)


@pytest.mark.parametrize("name", list_pruners())
def test_ratio_zero_keeps_everything_bit_identical(gen, name):
    batch = make_batch(gen)
    sel = from_conf(name, ratio=0.0).select(batch)
    full = Selection.full(batch)
    assert torch.equal(sel.current, full.current) and torch.equal(sel.history, full.history)
    cur, hist = sel.gather(batch)
    assert torch.equal(cur, batch.features) and torch.equal(hist, batch.history.flatten(1, 2))


@pytest.mark.parametrize("name", FRAME_PRUNERS)
def test_seeded_determinism_and_batch_invariance(gen, name):
    batch = make_batch(gen)
    a = from_conf(name, ratio=0.7, seed=3).select(batch)
    b = from_conf(name, ratio=0.7, seed=3).select(batch)
    assert torch.equal(a.current, b.current) and torch.equal(a.history, b.history)
    p = from_conf(name, ratio=0.7, seed=3)
    singles = [
        p.select(
            TokenBatch(
                batch.features[i : i + 1],
                attention=batch.attention[i : i + 1],
                history=batch.history[i : i + 1],
                history_attention=batch.history_attention[i : i + 1],
                text=batch.text[i : i + 1],
            )
        )
        for i in range(2)
    ]
    assert torch.equal(torch.cat([s.current for s in singles]), a.current)
    assert torch.equal(torch.cat([s.history for s in singles]), a.history)
    if a.current_tokens is not None:
        torch.testing.assert_close(torch.cat([s.current_tokens for s in singles]), a.current_tokens)


@pytest.mark.parametrize("name", [n for n in FRAME_PRUNERS if n != "random"])
def test_float32_and_float64_agree(gen, name):
    batch64 = make_batch(gen)
    batch32 = TokenBatch(
        batch64.features.float(),
        attention=batch64.attention.float(),
        history=batch64.history.float(),
        history_attention=batch64.history_attention.float(),
        text=batch64.text.float(),
    )
    a = from_conf(name, ratio=0.8).select(batch64)
    b = from_conf(name, ratio=0.8).select(batch32)
    assert torch.equal(a.current, b.current) and torch.equal(a.history, b.history)


def test_random_is_uniform_fresh_per_frame_and_seeded(gen):
    from pruners.random import random_scores

    batch = make_batch(gen)
    first = build_pruner("random", ratio=0.8, seed=1).select(batch).current
    assert not torch.equal(first[0], first[1])  # different frames, different subsets
    assert not torch.equal(build_pruner("random", ratio=0.8, seed=2).select(batch).current, first)
    s = random_scores(torch.randn(4, 729, 8, generator=gen), seed=0)
    assert 0.0 <= float(s.min()) and float(s.max()) < 1.0
    assert abs(float(s.mean()) - 0.5) < 0.02 and abs(float(s.var()) - 1 / 12) < 0.005
    counts = torch.bincount((s * 10).long().flatten(), minlength=10).double()
    assert float(counts.min()) > 0.8 * float(counts.mean())


@pytest.mark.parametrize("name", LLM_PRUNERS)
def test_llm_pruners_keep_every_token_before_the_llm_and_prune_inside(gen, name):
    batch = make_batch(gen)
    p = from_conf(name, ratio=0.8)
    sel = p.select(batch)
    assert torch.equal(sel.current, Selection.full(batch).current)
    n_vis, start, n_text = 4 * 49, 3, 6
    emb = torch.randn(1, start + n_vis + n_text, 16, generator=gen, dtype=torch.float64)
    vis = torch.arange(start, start + n_vis)
    p.prepare_llm(emb, vis, num_frames=4)
    assert p.budget == 4 * keep_count(49, 0.8)
    attn = torch.rand(1, 2, n_text, emb.shape[1], generator=gen, dtype=torch.float64).softmax(-1)
    if p.attention_from == "keys":  # DART: the layer's keys and the final norm of its output instead
        keys = torch.randn(1, emb.shape[1], 8, generator=gen, dtype=torch.float64)
        out = p.prune_with_keys(p.llm_layers[0], keys, emb, emb, vis)
    else:
        out = p.prune_in_llm(p.llm_layers[0], attn, emb, vis)
    assert len(set(out.keep[0].tolist())) == out.keep.shape[1] and int(out.keep.max()) < n_vis
    if name in ("fastv", "dart"):
        assert out.keep.shape[1] == p.visual_counts(n_vis, num_frames=4)[0] >= p.budget * (name == "fastv")


def test_requires_attention_is_reported(gen):
    batch = TokenBatch(torch.randn(1, 9, 4, generator=gen))
    with pytest.raises(ValueError, match=r"needs TokenBatch fields \['attention'\]"):
        build_pruner("vispruner").select(batch)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"ratio": 1.0}, r"ratio must be in \[0, 1\)"),
        ({"ratio": -0.1}, "ratio"),
        ({"keep": 0}, "keep"),
        ({"history_budget": "all"}, "history_budget must be one of"),
    ],
)
def test_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        build_pruner("ours", **kwargs)


def test_keep_larger_than_frame_is_rejected(gen):
    with pytest.raises(ValueError, match=r"keep must be in \[1, 49\]"):
        build_pruner("ours", keep=50).select(make_batch(gen))


def clip_batch(gen, b=1, t=3, n=36, d=16, dtype=torch.float64):
    """A 6 x 6 grid (MustDrop's 3 x 3 windows divide it) of random tokens."""
    return TokenBatch(
        torch.randn(b, n, d, generator=gen, dtype=dtype),
        attention=torch.rand(b, n, generator=gen, dtype=dtype),
        history=torch.randn(b, t, n, d, generator=gen, dtype=dtype) if t else None,
        history_attention=torch.rand(b, t, n, generator=gen, dtype=dtype) if t else None,
        grid=(6, 6),
    )


@pytest.mark.parametrize("name", CLIP_PRUNERS)
@pytest.mark.parametrize("t", [0, 1, 4, 8])
def test_clip_pruners_keep_unique_ascending_indices_of_each_part(gen, name, t):
    batch = clip_batch(gen, t=t)
    sel = from_conf(name, ratio=0.8).select(batch)
    assert sel.current.shape[0] == 1 and (sel.history is None) == (t == 0)
    for row, size in [(sel.current[0], 36)] + ([] if t == 0 else [(sel.history[0], 36 * t)]):
        assert row.unique().numel() == row.numel() and bool((row.diff() > 0).all())
        assert 0 <= int(row.min()) and int(row.max()) < size
    cur, hist = sel.gather(batch)
    assert cur.shape == (1, sel.current.shape[1], 16) and torch.isfinite(cur).all()
    assert t == 0 or (hist.shape == (1, sel.history.shape[1], 16) and torch.isfinite(hist).all())
    kept = sel.current.shape[1] + (0 if t == 0 else sel.history.shape[1])
    assert keep_count(36, 0.8) <= kept < 36 * (t + 1) or name == "dycoke"


@pytest.mark.parametrize("name", CLIP_PRUNERS)
def test_clip_pruners_are_deterministic_and_agree_across_dtypes(gen, name):
    batch64 = clip_batch(gen, t=8)
    batch32 = TokenBatch(
        batch64.features.float(),
        attention=batch64.attention.float(),
        history=batch64.history.float(),
        history_attention=batch64.history_attention.float(),
        grid=(6, 6),
    )
    a, b = from_conf(name, ratio=0.7).select(batch64), from_conf(name, ratio=0.7).select(batch64)
    assert torch.equal(a.current, b.current) and torch.equal(a.history, b.history)
    c = from_conf(name, ratio=0.7).select(batch32)
    assert torch.equal(a.current, c.current) and torch.equal(a.history, c.history)


@pytest.mark.parametrize("name", CLIP_PRUNERS)
def test_clip_pruners_batch_like_single_samples_or_refuse(gen, name):
    pair = clip_batch(gen, b=2, t=8)
    p = from_conf(name, ratio=0.7)
    singles = [
        p.select(
            TokenBatch(
                pair.features[i : i + 1],
                attention=pair.attention[i : i + 1],
                history=pair.history[i : i + 1],
                history_attention=pair.history_attention[i : i + 1],
                grid=(6, 6),
            )
        )
        for i in range(2)
    ]
    if len({s.current.shape[1] for s in singles}) > 1 or len({s.history.shape[1] for s in singles}) > 1:
        with pytest.raises(ValueError, match="use B = 1"):
            p.select(pair)
        return
    both = p.select(pair)
    assert torch.equal(torch.cat([s.current for s in singles]), both.current)
    assert torch.equal(torch.cat([s.history for s in singles]), both.history)

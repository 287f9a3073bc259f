"""DivPrune, VisPruner, VisionZip, ToMe, FastV and token merging against float64 references."""

import numpy as np
import pytest
import references as ref
import torch

from pruners import LLMPruner, build_pruner, list_pruners, merge_into_kept
from pruners.divprune import divprune_select
from pruners.fastv import fastv_scores, fastv_select
from pruners.tome import tome_select
from pruners.types import TokenBatch
from pruners.visionzip import visionzip_select
from pruners.vispruner import siglip_attention_scores, vispruner_select


def rand(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


@pytest.mark.parametrize("k", [218, 146, 72])
def test_divprune_matches_reference_real_shapes(gen, k):
    f = rand(gen, 729, 1152)
    assert divprune_select(f, k).tolist() == ref.divprune(f.numpy(), k)


def test_divprune_adversarial(gen):
    base = rand(gen, 3, 6)
    f = torch.cat([base, base, torch.zeros(2, 6, dtype=torch.float64), base[:2]])  # N = 10
    got = divprune_select(f, 10)
    assert sorted(got.tolist()) == list(range(10))  # upstream would re-pick here
    assert got.tolist() == ref.divprune(f.numpy(), 10)
    assert divprune_select(torch.eye(10, dtype=torch.float64), 10).tolist() == list(range(10))
    assert divprune_select(f[:1], 1).tolist() == [0]
    assert divprune_select(f, 1).tolist() == ref.divprune(f.numpy(), 1)


def test_divprune_batch(gen):
    f = rand(gen, 3, 40, 8)
    got = divprune_select(f, 7)
    assert [g.tolist() for g in got] == [ref.divprune(x.numpy(), 7) for x in f]


@pytest.mark.parametrize("k", [218, 146, 72, 71, 7, 1, 729])
def test_vispruner_matches_reference_real_shapes(gen, k):
    f = rand(gen, 729, 1152)
    att = torch.rand(729, generator=gen, dtype=torch.float64)
    got = vispruner_select(f, att, k)
    assert len(set(got.tolist())) == k
    assert got.tolist() == ref.vispruner(f.numpy(), att.numpy(), k)


@pytest.mark.parametrize(
    "n, k, ratio", [(10, 3, 0.5), (10, 10, 0.5), (10, 1, 0.5), (11, 4, 0.0), (10, 5, 1.0), (576, 16, 0.75)]
)
def test_vispruner_small_and_odd_cases_return_k(gen, n, k, ratio):
    f = rand(gen, n, 6)
    att = torch.rand(n, generator=gen, dtype=torch.float64)
    got = vispruner_select(f, att, k, ratio)
    assert len(set(got.tolist())) == k
    assert got.tolist() == ref.vispruner(f.numpy(), att.numpy(), k, ratio)
    assert got[: int(k * ratio)].tolist() == ref.order_desc(att.tolist())[: int(k * ratio)]


def test_vispruner_ties_and_duplicates():
    f = torch.cat([torch.eye(5, dtype=torch.float64)] * 2)  # every token has an exact duplicate
    att = torch.ones(10, dtype=torch.float64)
    got = vispruner_select(f, att, 6)
    assert got.tolist() == ref.vispruner(f.numpy(), att.numpy(), 6)
    assert got[:3].tolist() == [0, 1, 2]


def test_siglip_attention_scores(gen):
    attn = torch.rand(2, 3, 7, 7, generator=gen, dtype=torch.float64).softmax(-1)
    got = siglip_attention_scores(attn)
    assert got.shape == (2, 7)
    np.testing.assert_allclose(got[1].numpy(), ref.siglip_scores(attn[1].numpy()), atol=1e-15)
    with pytest.raises(ValueError, match="square"):
        siglip_attention_scores(attn[..., :5])


def test_merge_into_kept_matches_reference(gen):
    f = rand(gen, 2, 60, 8)
    kept = torch.stack([torch.randperm(60, generator=gen)[:9].sort().values for _ in range(2)])
    got = merge_into_kept(f, kept)
    for b in range(2):
        np.testing.assert_allclose(got[b].numpy(), ref.merge_into_kept(f[b].numpy(), kept[b].tolist()), atol=1e-12)
    full = torch.arange(60).expand(2, 60)
    assert torch.equal(merge_into_kept(f, full), f)


@pytest.mark.parametrize("dominant, contextual", [(61, 11), (54, 10), (72, 0), (1, 5), (5, 724)])
def test_visionzip_matches_reference(gen, dominant, contextual):
    f = rand(gen, 729, 32)
    att = torch.rand(729, generator=gen, dtype=torch.float64)
    kept, tokens = visionzip_select(f, att, dominant, contextual)
    rk, rt = ref.visionzip(f.numpy(), att.numpy(), dominant, contextual)
    assert kept.tolist() == rk
    np.testing.assert_allclose(tokens.numpy(), rt, atol=1e-12)


@pytest.mark.parametrize("n, k", [(729, 72), (729, 218), (730, 146), (37, 1), (37, 36), (12, 12)])
def test_tome_matches_reference(gen, n, k):
    f = rand(gen, n, 24)
    kept, tokens = tome_select(f, k)
    rk, rt = ref.tome(f.numpy(), k)
    assert kept.tolist() == rk
    np.testing.assert_allclose(tokens.numpy(), rt, atol=1e-12)


def test_tome_adversarial_and_batched(gen):
    base = rand(gen, 4, 6)
    f = torch.cat([base, base, torch.zeros(3, 6, dtype=torch.float64), base[:1]])  # N = 12: duplicates, zeros
    for k in (1, 2, 5, 7, 12):
        kept, tokens = tome_select(f, k)
        rk, rt = ref.tome(f.numpy(), k)
        assert kept.tolist() == rk and len(set(rk)) == k
        np.testing.assert_allclose(tokens.numpy(), rt, atol=1e-12)
    dup = torch.eye(6, dtype=torch.float64)
    dup[3] = dup[2]  # A member 2 is B member 3's exact duplicate: the one link of cosine 1
    kept, tokens = tome_select(dup, 5)
    assert kept.tolist() == [0, 1, 3, 4, 5] and torch.equal(tokens, dup[[0, 1, 3, 4, 5]])
    # all cosines 0: every link goes to the first B member, the lowest A members merge first;
    # pass 1 merges 0 and 2 into 1, leaving [4, 1, 3]; pass 2 merges 4 into 1
    assert tome_select(torch.zeros(5, 3, dtype=torch.float64), 2)[0].tolist() == [1, 3]
    batch = rand(gen, 2, 3, 50, 8)
    kept, tokens = tome_select(batch.to(torch.float32), 9)
    assert kept.shape == (2, 3, 9) and tokens.shape == (2, 3, 9, 8) and tokens.dtype == torch.float32
    for i in range(2):
        for j in range(3):
            rk, rt = ref.tome(batch[i, j].numpy(), 9)
            assert kept[i, j].tolist() == rk
            np.testing.assert_allclose(tokens[i, j].numpy(), rt, atol=1e-5)
    assert torch.equal(tome_select(f, 12)[1], f)


def test_fastv_scores_and_select(gen):
    attn = torch.rand(2, 4, 20, 20, generator=gen, dtype=torch.float64).softmax(-1)
    s = fastv_scores(attn, torch.arange(3, 13))
    np.testing.assert_allclose(s.numpy(), attn[:, :, -1, 3:13].mean(1).numpy())
    sel = fastv_select(s, 4)
    assert sel[0].tolist() == ref.order_desc(s[0].tolist())[:4]
    assert fastv_select(torch.zeros(5, dtype=torch.float64), 3).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="visual_index"):
        fastv_scores(attn, torch.arange(15, 25))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda f, a: divprune_select(f, 0), r"k must be in \[1, 10\]"),
        (lambda f, a: vispruner_select(f, a, 3, important_ratio=2.0), "important_ratio"),
        (lambda f, a: vispruner_select(f, a[:4], 3), "attention shape"),
        (lambda f, a: visionzip_select(f, a, 8, 3), r"dominant \+ contextual must be in \[1, 10\]"),
        (lambda f, a: visionzip_select(f, a, 0, 3), r"dominant must be in"),
        (lambda f, a: fastv_select(a, 11), r"k must be in \[1, 10\]"),
        (lambda f, a: tome_select(f, 0), r"k must be in \[1, 10\]"),
        (lambda f, a: tome_select(a, 1), r"features must have shape \(\.\.\., N, D\)"),
    ],
)
def test_bad_input(gen, call, match):
    f, a = rand(gen, 10, 4), torch.rand(10, generator=gen, dtype=torch.float64)
    with pytest.raises(ValueError, match=match):
        call(f, a)


@pytest.mark.slow
@pytest.mark.parametrize("name", [p for p in list_pruners() if not isinstance(build_pruner(p), LLMPruner)])
def test_every_frame_pruner_selects_among_20000_tokens(name):
    gen = torch.Generator().manual_seed(0)
    features = torch.randn(1, 20_000, 8, generator=gen)  # a long episode's pooled history, or a larger tower
    text = torch.randn(1, 5, 8, generator=gen)
    batch = TokenBatch(features, attention=torch.rand(1, 20_000, generator=gen), text=text, grid=(100, 200))
    sel = build_pruner(name, ratio=0.9).select(batch)
    # one frame: DyCoke keeps it whole; MustDrop's 2 x 2 windows (the grid does not divide by 3) keep N / 4 at least
    k = {"none": 20_000, "dycoke": 20_000, "mustdrop": 5_000}.get(name, 2_000)
    assert sel.current.shape == (1, k) and sel.current.unique().numel() == k


@pytest.mark.parametrize("neighbours", [32, 1])  # 1: most maxima come from the fallback over all of b
def test_vispruner_matches_the_reference_through_many_passes_and_neighbour_refreshes(neighbours, monkeypatch):
    from pruners import vispruner

    monkeypatch.setattr(vispruner, "_NEIGHBOURS", neighbours)
    gen = torch.Generator().manual_seed(1)
    f, att = (
        torch.randn(800, 24, dtype=torch.float64, generator=gen),
        torch.rand(800, dtype=torch.float64, generator=gen),
    )
    assert vispruner_select(f, att, 40).tolist() == ref.vispruner(f.numpy(), att.numpy(), 40)  # 95 passes, 780 -> 20


@pytest.mark.slow
@pytest.mark.parametrize("name", [p for p in list_pruners() if isinstance(build_pruner(p), LLMPruner)])
def test_every_llm_pruner_prunes_20000_visual_tokens_at_each_of_its_layers(name):
    gen = torch.Generator().manual_seed(0)
    v, text, c, heads = 20_000, 6, 16, 2  # 20,000 visual tokens of 20 frames, then the instruction
    pruner = build_pruner(name, ratio=0.9)
    embeds = torch.randn(1, v + text, c, generator=gen)
    visual = torch.arange(v)
    pruner.prepare_llm(embeds, visual, num_frames=20)
    hidden, counts = embeds, []
    for layer in pruner.llm_layers:
        if pruner.attention_from == "keys":  # DART: post-RoPE keys and the final-norm hidden states
            out = pruner.prune_with_keys(
                layer, torch.randn(1, hidden.shape[1], c, generator=gen), hidden, hidden, visual
            )
        else:
            attn = torch.rand(1, heads, text, hidden.shape[1], generator=gen).softmax(dim=-1)  # (B, H, T, L)
            out = pruner.prune_in_llm(layer, attn, hidden, visual)
        keep = out.keep[0]
        assert (
            keep.unique().numel() == keep.numel() and bool((keep.diff() > 0).all()) and int(keep[-1]) < visual.numel()
        )
        kept = [hidden[:, visual[keep]]] + ([] if out.extra is None else [out.extra])
        hidden = torch.cat(kept + [hidden[:, visual[-1] + 1 :]], dim=1)
        visual = torch.arange(hidden.shape[1] - text)
        counts.append(visual.numel())
    assert tuple(counts) == pruner.visual_counts(v, num_frames=20) and counts[-1] < v

"""FastVID's DySeg + STPrune + DTM against a float64 reference written from the contract with plain loops."""

import math

import numpy as np
import pytest
import torch
from references import vector_cos

from pruners.fastvid import fastvid_select

EPS = np.finfo(np.float64).eps


# --- reference (numpy, float64, loops; written from DESIGN.md, not from pruners/fastvid.py) ------


def ref_segments(g, c, tau):
    """Lists of frames per segment: cuts after the c - 1 smallest s_t (ties lowest t) and every s_t < tau."""
    t = len(g)
    s = [vector_cos(g[i], g[i + 1]) for i in range(t - 1)]
    cuts = set(sorted(range(t - 1), key=lambda i: (s[i], i))[: c - 1]) | {i for i in range(t - 1) if s[i] < tau}
    segments, start = [], 0
    for f in range(t):
        if f in cuts or f == t - 1:
            segments.append(list(range(start, f + 1)))
            start = f + 1
    return segments


def ref_scores(x, noise):
    """DPC-kNN scores delta * rho of one frame's non-salient tokens x (M, D)."""
    m, d = x.shape
    dist = np.empty((m, m))
    for i in range(m):
        dist[i] = np.sqrt(((x - x[i]) ** 2).sum(axis=1)) / math.sqrt(d)
    rho = np.array([math.exp(-float(np.mean(np.sort(dist[i])[:4] ** 2))) + noise[i] for i in range(m)])
    score = np.empty(m)
    for i in range(m):
        higher = rho > rho[i]
        score[i] = (dist[i][higher].min() if higher.any() else dist.max()) * rho[i]
    return score


def ref_merge(anchors, sources, beta):
    """Each source joins its highest-cosine anchor (the first in the given order on ties); anchors whose
    mutual cosine is 1 count as one direction, the cosine of the first of them."""
    a = np.array(anchors)  # (k, D)
    na = np.sqrt((a * a).sum(axis=1))
    k = len(anchors)
    first = [next(i for i in range(k) if i == j or vector_cos(a[i], a[j]) == 1.0) for j in range(k)]
    joined = [[] for _ in anchors]
    for x in sources:
        nx = math.sqrt(float((x * x).sum()))
        cos = np.zeros(k)
        ok = (na > 0) & (nx > 0)
        cos[ok] = (a[ok] * x).sum(axis=1) / (na[ok] * nx)
        cos[cos >= 1.0 - 64 * EPS] = 1.0
        cos = cos[first]  # anchors of one direction share the lowest one's cosine
        joined[int(np.argmax(cos))].append(x)
    out = []
    for anchor, group in zip(anchors, joined):
        w = max(1.0 / (len(group) + 1), beta)
        mean = np.mean(group, axis=0) if group else np.zeros_like(anchor)
        out.append(w * anchor + (1 - w) * mean)
    return out


def ref_fastvid(h, att, g, ratio=0.1, c=8, tau=0.9, d=0.4, p=4, beta=0.6, noise=None):
    """h (T, N, D), att (T, N), g (T, Dg), noise (T, N) or None -> (sorted flat indices, tokens (K, D))."""
    t, n, _ = h.shape
    noise = np.zeros((t, n)) if noise is None else noise
    r = int(n * ratio)
    s = r - int(r * d)
    cc = r - s
    kept = {}
    rest, score = {}, {}
    for f in range(t):
        order = sorted(range(n), key=lambda i: (-float(att[f, i]), i))
        for i in order[:s]:
            kept[f * n + i] = h[f, i]
        rest[f] = sorted(order[s:])
    for seg in ref_segments(g, c, tau):
        length = len(seg)
        for j, f in enumerate(seg):
            k = (cc * length) // math.ceil(length / p) if (length - 1 - j) % p == 0 else 0
            if k == 0:
                continue
            if f not in score:
                score[f] = ref_scores(h[f, rest[f]], noise[f, rest[f]])
            top = sorted(range(len(rest[f])), key=lambda i: (-score[f][i], i))[:k]
            anchors = [rest[f][i] for i in sorted(top)]
            frames = [f] if k == cc else seg
            sources = [h[q, i] for q in frames for i in rest[q]]
            for i, tok in zip(anchors, ref_merge([h[f, i] for i in anchors], sources, beta)):
                kept[f * n + i] = tok
    idx = sorted(kept)
    return idx, np.array([kept[i] for i in idx]).reshape(len(idx), h.shape[2])


# --- helpers -------------------------------------------------------------------------------------


def check(h, att, g, **kw):
    """Run both, compare index for index and tokens to 1e-12; return the kept indices."""
    noise = kw.pop("density_noise", None)
    names = {"retention_ratio": "ratio", "dyseg_c": "c", "dyseg_tau": "tau", "stprune_d": "d", "dtm_p": "p"}
    ref_kw = {names.get(key, key.replace("dtm_", "")): v for key, v in kw.items()}
    kept, tokens = fastvid_select(h, att, g, density_noise=noise, **kw)
    want, want_tokens = ref_fastvid(
        h.numpy(), att.numpy(), g.numpy(), noise=None if noise is None else noise.numpy(), **ref_kw
    )
    assert kept.dtype == torch.long and tokens.dtype == h.dtype
    assert kept.tolist() == want
    assert tokens.shape == (len(want), h.shape[2])
    np.testing.assert_allclose(tokens.numpy(), want_tokens, rtol=0, atol=1e-12)
    return kept.tolist()


def rand(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


def walk(gen, t, dg=16, step=0.3):
    """Global features drifting from frame to frame (cosines of neighbours spread around 0.9)."""
    return torch.cumsum(rand(gen, t, dg) * step, dim=0) + rand(gen, 1, dg)


def clip(seed, t, n, d, dg=16):
    gen = torch.Generator().manual_seed(seed)
    return rand(gen, t, n, d), torch.rand(t, n, generator=gen, dtype=torch.float64), walk(gen, t, dg)


# --- random inputs -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "seed, t, n, d, kw",
    [
        (0, 6, 40, 8, dict(retention_ratio=0.5, dyseg_c=3, dyseg_tau=0.9, stprune_d=0.4, dtm_p=2)),
        (1, 8, 50, 16, dict(retention_ratio=0.3, dyseg_c=2, dyseg_tau=0.5, stprune_d=0.5, dtm_p=3)),
        (2, 9, 64, 12, dict(retention_ratio=0.25, dyseg_c=4, dyseg_tau=0.95, stprune_d=0.6, dtm_p=4, dtm_beta=0.3)),
        (3, 7, 30, 5, dict(retention_ratio=0.4, dyseg_c=1, dyseg_tau=-2.0, stprune_d=0.3, dtm_p=2, dtm_beta=1.0)),
        (4, 5, 36, 6, dict(retention_ratio=0.6, dyseg_c=2, dyseg_tau=0.99, stprune_d=1.0, dtm_p=1, dtm_beta=0.0)),
        (5, 10, 20, 4, dict(retention_ratio=0.2, dyseg_c=3, dyseg_tau=0.0, stprune_d=0.9, dtm_p=5)),
    ],
)
def test_matches_reference_random(seed, t, n, d, kw):
    h, att, g = clip(seed, t, n, d)
    check(h, att, g, **kw)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_reference_with_noise(seed):
    h, att, g = clip(10 + seed, 8, 48, 8)
    noise = torch.rand(8, 48, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 1e-6
    check(h, att, g, retention_ratio=0.4, dyseg_c=2, dyseg_tau=0.9, density_noise=noise)


def test_defaults_match_reference():
    h, att, g = clip(20, 8, 100, 8)
    check(h, att, g)


@pytest.mark.slow
@pytest.mark.parametrize(
    "t, c, ratio, r",
    [(8, 8, 0.1, 72), (9, 8, 0.2, 145), (9, 4, 0.1, 72), (9, 2, 0.3, 218), (8, 3, 0.2, 145)],
)
def test_matches_reference_streamvln_shape(t, c, ratio, r):
    """729 tokens per frame, D = 3584 scaled down to 128; ratio 0.3 / 0.2 / 0.1 -> R = 218 / 145 / 72."""
    gen = torch.Generator().manual_seed(100 + t + c)
    h, att = rand(gen, t, 729, 128), torch.rand(t, 729, generator=gen, dtype=torch.float64)
    g = walk(gen, t, 1152, step=0.05)
    assert int(729 * ratio) == r
    kept = check(h, att, g, retention_ratio=ratio, dyseg_c=c, dyseg_tau=0.9)
    s = r - int(r * 0.4)
    assert len(kept) <= t * r and len(kept) >= t * s
    if c == t:  # every segment is one frame
        assert len(kept) == t * r


# --- adversarial inputs --------------------------------------------------------------------------


def test_attention_ties_go_to_lowest_index():
    h, _, g = clip(30, 6, 40, 6)
    att = torch.zeros(6, 40, dtype=torch.float64)
    att[:, ::3] = 1.0  # 14 tied maxima per frame, S = 6: the first six multiples of 3
    kept = check(h, att, g, retention_ratio=0.25, dyseg_c=6, stprune_d=0.4)
    r = 10
    s = r - int(r * 0.4)
    for f in range(6):
        assert set(range(0, 18, 3)) <= {i - f * 40 for i in kept if f * 40 <= i < (f + 1) * 40}
    assert len(kept) == 6 * r and s == 6


def test_all_equal_attention_salient_are_the_first_tokens():
    h, _, g = clip(31, 4, 20, 3)
    att = torch.ones(4, 20, dtype=torch.float64)
    kept, tokens = fastvid_select(h, att, g, retention_ratio=1.0, dyseg_c=4, stprune_d=0.0)
    assert kept.tolist() == list(range(80))  # S = R = N: everything salient, nothing merged
    assert torch.equal(tokens, h.reshape(80, 3))


@pytest.mark.parametrize("seed", range(4))
def test_density_ties_from_duplicated_tokens(seed):
    """Each token appears three times in its frame: densities, deltas and scores tie in triples."""
    gen = torch.Generator().manual_seed(40 + seed)
    base = rand(gen, 6, 12, 5)
    h = base.repeat_interleave(3, dim=1)[:, torch.randperm(36, generator=gen)]
    att = torch.rand(6, 36, generator=gen, dtype=torch.float64)
    check(h, att, walk(gen, 6), retention_ratio=0.5, dyseg_c=2, dyseg_tau=0.9, stprune_d=0.5, dtm_p=2)


@pytest.mark.parametrize("seed", range(6))
def test_lattice_ties_in_density_and_cosine(seed):
    """Tokens in {0, 1}^3 (8 vectors among 40 tokens, zero included): exact distance, density, score and
    cosine ties (equal cosines of 0/1 vectors are sums of equal terms, so they tie exactly in any order)."""
    gen = torch.Generator().manual_seed(50 + seed)
    h = torch.randint(0, 2, (6, 40, 3), generator=gen).to(torch.float64)
    att = torch.randint(0, 3, (6, 40), generator=gen).to(torch.float64)
    g = torch.randint(0, 2, (6, 4), generator=gen).to(torch.float64)
    check(h, att, g, retention_ratio=0.5, dyseg_c=2, dyseg_tau=0.5, stprune_d=0.6, dtm_p=2)


def test_cosine_tie_goes_to_lowest_anchor():
    """Sparse tokens: e1 + e2 has the same cosine to anchors e1 and e2 and joins the lower-index one."""
    e = torch.eye(4, dtype=torch.float64)
    frame = torch.stack([e[0], e[0] + e[1], e[1], e[1], e[2], e[2], e[3], e[0], e[3], e[2]])  # (10, 4)
    h = frame.expand(4, 10, 4).clone()
    att = torch.zeros(4, 10, dtype=torch.float64)
    g = torch.eye(4, dtype=torch.float64)  # s_t = 0: every frame its own segment
    kept = check(h, att, g, retention_ratio=0.4, dyseg_c=4, stprune_d=1.0)  # S = 0, C = 4 anchors per frame
    assert len(kept) == 16


def test_zero_vectors():
    """Zero tokens and zero global features: cosine 0 with anything (s_t = 0, joins the first anchor)."""
    h, att, g = clip(60, 6, 30, 4)
    h[:, ::4] = 0.0
    g[2] = 0.0
    check(h, att, g, retention_ratio=0.4, dyseg_c=2, dyseg_tau=0.5, stprune_d=0.5, dtm_p=2)
    h = torch.zeros(6, 30, 4, dtype=torch.float64)
    kept = check(h, att, torch.zeros(6, 4, dtype=torch.float64), retention_ratio=0.4, dyseg_c=3)
    assert len(kept) > 0


def test_duplicated_frames_one_segment():
    """Identical frames: s_t = 1 exactly (no tau cut even at tau = 1), one segment of all 5 frames;
    R = 12, S = C = 6, dtm_p = 2: frames 0, 2, 4 get (6 * 5) // 3 = 10 anchors each, the same ones."""
    h, att, g = clip(70, 1, 40, 6)
    h, att, g = h.expand(5, 40, 6).clone(), att.expand(5, 40).clone(), g.expand(5, 16).clone()
    kept, tokens = fastvid_select(h, att, g, retention_ratio=0.3, dyseg_c=1, dyseg_tau=1.0, stprune_d=0.5, dtm_p=2)
    assert check(h, att, g, retention_ratio=0.3, dyseg_c=1, dyseg_tau=1.0, stprune_d=0.5, dtm_p=2) == kept.tolist()
    per_frame = [[i % 40 for i in kept.tolist() if i // 40 == f] for f in range(5)]
    assert [len(p) for p in per_frame] == [16, 6, 16, 6, 16]
    assert per_frame[0] == per_frame[2] == per_frame[4]
    assert torch.equal(tokens[:16], tokens[22:38]) and torch.equal(tokens[:16], tokens[44:])


def test_duplicated_frames_among_distinct_ones():
    h, att, g = clip(71, 8, 32, 5)
    for src, dst in [(1, 2), (4, 5), (5, 6)]:
        h[dst], att[dst], g[dst] = h[src], att[src], g[src]
    check(h, att, g, retention_ratio=0.5, dyseg_c=3, dyseg_tau=0.9, stprune_d=0.5, dtm_p=2)


def test_smallest_legal_t_all_segments_single_frames():
    """T = dyseg_c: the T - 1 smallest s_t are all the gaps, so every frame keeps exactly R tokens."""
    h, att, g = clip(80, 5, 30, 4)
    kept = check(h, att, g, retention_ratio=0.4, dyseg_c=5, dyseg_tau=-2.0)
    assert len(kept) == 5 * 12
    assert [sum(1 for i in kept if i // 30 == f) for f in range(5)] == [12] * 5


def test_t_equals_one():
    h, att, g = clip(81, 1, 30, 4)
    kept = check(h, att, g, retention_ratio=0.4, dyseg_c=1)
    assert len(kept) == 12


def test_dtm_p_larger_than_segment():
    """One segment of 6 frames with dtm_p = 10: all C * 6 anchors on the last frame."""
    h, att, g = clip(90, 6, 60, 6)
    kept = check(h, att, g, retention_ratio=0.2, dyseg_c=1, dyseg_tau=-2.0, stprune_d=0.5, dtm_p=10)
    assert sum(1 for i in kept if i // 60 == 5) == 6 + 6 * 6  # S = 6 salient + 36 anchors
    assert all(sum(1 for i in kept if i // 60 == f) == 6 for f in range(5))


def test_count_equal_c_in_a_multi_frame_segment_drops_the_middle_frame():
    """C = 1, L = 3, dtm_p = 2: frames 0 and 2 get (1 * 3) // 2 = 1 = C anchor from their own tokens;
    frame 1's non-salient tokens are merged nowhere (upstream quirk)."""
    h, att, g = clip(91, 3, 20, 4)
    kept = check(h, att, g, retention_ratio=0.2, dyseg_c=1, dyseg_tau=-2.0, stprune_d=0.25, dtm_p=2)
    assert [sum(1 for i in kept if i // 20 == f) for f in range(3)] == [4, 3, 4]


def test_dtm_p_one_every_frame_merges_its_own():
    h, att, g = clip(92, 5, 24, 4)
    kept = check(h, att, g, retention_ratio=0.5, dyseg_c=1, dyseg_tau=-2.0, dtm_p=1)
    assert len(kept) == 5 * 12


@pytest.mark.parametrize("d, s", [(0.4, 1), (1.0, 0), (0.0, 1)])
def test_retention_giving_r_one(d, s):
    """R = int(30 * 0.05) = 1: S = 1 - int(d), C = 1 - S; C = 0 keeps the top-attention token only."""
    h, att, g = clip(100, 6, 30, 4)
    kept, tokens = fastvid_select(h, att, g, retention_ratio=0.05, dyseg_c=6, stprune_d=d)
    assert [i // 30 for i in kept.tolist()] == list(range(6))  # single-frame segments: one token each
    assert check(h, att, g, retention_ratio=0.05, dyseg_c=6, stprune_d=d) == kept.tolist()
    if s == 1:
        assert kept.tolist() == [f * 30 + int(att[f].argmax()) for f in range(6)]
        assert torch.equal(tokens, h.reshape(180, 4)[kept])
    check(h, att, g, retention_ratio=0.05, dyseg_c=2, stprune_d=d)


def test_salient_tokens_are_returned_unchanged():
    h, att, g = clip(110, 6, 50, 8)
    kept, tokens = fastvid_select(h, att, g, retention_ratio=0.4, dyseg_c=2)
    r = 20
    s = r - int(r * 0.4)
    salient = {
        f * 50 + i for f in range(6) for i in torch.sort(att[f], descending=True, stable=True).indices[:s].tolist()
    }
    rows = [j for j, i in enumerate(kept.tolist()) if i in salient]
    assert len(rows) == 6 * s
    assert torch.equal(tokens[rows], h.reshape(300, 8)[kept[rows]])
    assert kept.tolist() == sorted(set(kept.tolist()))


def test_noise_is_aligned_to_tokens_and_salient_entries_are_unused():
    h, att, g = clip(120, 6, 40, 5)
    noise = torch.rand(6, 40, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 1e-3
    kept, tokens = fastvid_select(h, att, g, retention_ratio=0.4, dyseg_c=2, density_noise=noise)
    r = 16
    s = r - int(r * 0.4)
    salient = torch.sort(att, dim=1, descending=True, stable=True).indices[:, :s]
    loud = noise.clone().scatter_(1, salient, 1e6)
    kept2, tokens2 = fastvid_select(h, att, g, retention_ratio=0.4, dyseg_c=2, density_noise=loud)
    assert torch.equal(kept, kept2) and torch.equal(tokens, tokens2)
    check(h, att, g, retention_ratio=0.4, dyseg_c=2, density_noise=noise)


def test_noise_breaks_duplicate_ties():
    """Without noise both copies of a duplicated token can be anchors; with noise the denser copy wins."""
    gen = torch.Generator().manual_seed(130)
    h = rand(gen, 4, 10, 3).repeat_interleave(2, dim=1)  # (4, 20, 3) pairs of copies
    att = torch.zeros(4, 20, dtype=torch.float64)
    g = torch.eye(4, dtype=torch.float64)
    kw = dict(retention_ratio=0.5, dyseg_c=4, stprune_d=1.0)
    kept = check(h, att, g, **kw)
    noise = torch.rand(4, 20, generator=gen, dtype=torch.float64) * 1e-6
    kept_noisy = check(h, att, g, density_noise=noise, **kw)
    assert len(kept) == len(kept_noisy) == 40
    assert kept != kept_noisy


def test_budget_mapping():
    """Project ratio (fraction removed) -> retention_ratio = 1 - ratio; explicit keep -> (keep + 0.5) / N."""
    for ratio, r in [(0.7, 218), (0.8, 145), (0.9, 72)]:
        assert int(729 * (1 - ratio)) == r == max(1, math.floor(729 * (1 - ratio) + 1e-9))
    for keep in range(1, 730):
        assert int(729 * ((keep + 0.5) / 729)) == keep
    assert int(729 * (1 / 729)) == 0  # why keep / N is not used
    h, att, g = clip(140, 3, 729, 2)
    for ratio, r in [(0.3, 218), (0.2, 145), (0.1, 72)]:
        kept, _ = fastvid_select(h, att, g, retention_ratio=ratio, dyseg_c=3)
        assert len(kept) == 3 * r  # three single-frame segments keep R each


def test_float32_and_bfloat16_inputs():
    h, att, g = clip(150, 6, 40, 8)
    kept64, tokens64 = fastvid_select(h, att, g, retention_ratio=0.4, dyseg_c=2)
    kept32, tokens32 = fastvid_select(h.float(), att.float(), g.float(), retention_ratio=0.4, dyseg_c=2)
    assert tokens32.dtype == torch.float32 and torch.equal(kept32, kept64)
    torch.testing.assert_close(tokens32, tokens64.float(), rtol=0, atol=1e-5)
    hb = h.to(torch.bfloat16)
    kept_b, tokens_b = fastvid_select(hb, att.float(), g.float(), retention_ratio=0.4, dyseg_c=2)
    kept_f, tokens_f = fastvid_select(hb.float(), att.float(), g.float(), retention_ratio=0.4, dyseg_c=2)
    assert tokens_b.dtype == torch.bfloat16 and torch.equal(kept_b, kept_f)
    assert torch.equal(tokens_b, tokens_f.to(torch.bfloat16))


# --- bad input -----------------------------------------------------------------------------------


def _good():
    h, att, g = clip(160, 4, 20, 3)
    return dict(hidden=h, attention=att, global_features=g, retention_ratio=0.5, dyseg_c=2)


@pytest.mark.parametrize(
    "name, value",
    [
        ("hidden", "not a tensor"),
        ("hidden", torch.zeros(4, 20)),
        ("hidden", torch.zeros(2, 4, 20, 3)),
        ("hidden", torch.zeros(4, 20, 3, dtype=torch.long)),
        ("hidden", torch.full((4, 20, 3), float("nan"))),
        ("hidden", torch.zeros(4, 0, 3)),
        ("attention", torch.zeros(4, 19)),
        ("attention", torch.zeros(3, 20)),
        ("attention", torch.full((4, 20), float("inf"))),
        ("attention", [0.0] * 20),
        ("global_features", torch.zeros(3, 16)),
        ("global_features", torch.zeros(4)),
        ("global_features", torch.zeros(4, 2, 8)),
        ("retention_ratio", 0.0),
        ("retention_ratio", 1.5),
        ("retention_ratio", "0.1"),
        ("retention_ratio", 0.04),  # R = int(20 * 0.04) = 0
        ("dyseg_c", 0),
        ("dyseg_c", 5),  # T = 4 < dyseg_c: upstream's topk raises
        ("dyseg_c", 2.0),
        ("dyseg_c", True),
        ("dyseg_tau", float("nan")),
        ("dyseg_tau", "0.9"),
        ("dyseg_tau", None),
        ("stprune_d", -0.1),
        ("stprune_d", 1.1),
        ("dtm_p", 0),
        ("dtm_p", 1.5),
        ("dtm_beta", 1.5),
        ("dtm_beta", -1),
        ("density_noise", torch.zeros(4, 19)),
        ("density_noise", torch.full((4, 20), float("nan"))),
        ("density_noise", np.zeros((4, 20))),
    ],
)
def test_bad_input_names_the_argument(name, value):
    kw = _good()
    kw[name] = value
    with pytest.raises(ValueError, match=name):
        fastvid_select(**kw)


def test_too_few_non_salient_tokens_for_the_density():
    """N = 8, R = 6, S = 5: M = 3 < 4 nearest neighbours (upstream's topk raises)."""
    h, att, g = clip(170, 3, 8, 3)
    with pytest.raises(ValueError, match=r"retention_ratio=0.75 with stprune_d=0.2 .* M = N - S = 3"):
        fastvid_select(h, att, g, retention_ratio=0.75, dyseg_c=3, stprune_d=0.2)
    kept, _ = fastvid_select(h, att, g, retention_ratio=0.75, dyseg_c=3, stprune_d=0.1)  # C = 0: no density
    assert len(kept) == 3 * 6


def test_more_anchors_than_tokens_on_a_frame():
    """One segment of 4 frames, dtm_p = 4: 4 * C = 40 anchors on a frame of M = 10 (upstream's topk raises)."""
    h, att, g = clip(180, 4, 20, 3)
    with pytest.raises(ValueError, match=r"retention_ratio=1.0 with dtm_p=4: a segment of 4 frames puts 40 anchors"):
        fastvid_select(h, att, g, retention_ratio=1.0, dyseg_c=1, dyseg_tau=-2.0, stprune_d=0.5)
    kept, _ = fastvid_select(h, att, g, retention_ratio=1.0, dyseg_c=4, stprune_d=0.5)  # single frames: fine
    assert len(kept) == 80

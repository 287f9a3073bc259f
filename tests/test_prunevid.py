"""PruneVid's pre-LLM merging and in-LLM selection against float64 references written from the contract."""

import math

import numpy as np
import pytest
import torch
from references import vector_cos

from pruners.prunevid import prunevid_llm_select, prunevid_select

# ---- references: numpy, float64, plain loops, written from docs/contracts_video_methods.md ----


def ref_dpc(x, num, k, noise):
    """x (M, C) -> (centers in descending-score order, assignment to center slots)."""
    m, c = x.shape
    dist = np.zeros((m, m))
    for i in range(m):
        dist[i] = np.sqrt(((x - x[i]) ** 2).sum(axis=1)) / math.sqrt(c)
    top = dist.max()
    rho = [math.exp(-sum(v * v for v in sorted(dist[i])[:k]) / k) + noise[i] for i in range(m)]
    delta = []
    for i in range(m):
        higher = [dist[i, j] for j in range(m) if rho[j] > rho[i]]
        delta.append(min(higher) if higher else top)
    score = [delta[i] * rho[i] for i in range(m)]
    centers = sorted(range(m), key=lambda i: (-score[i], i))[:num]
    assign = []
    for i in range(m):
        best = 0
        for slot in range(1, num):
            if dist[centers[slot], i] < dist[centers[best], i]:
                best = slot
        assign.append(best)
    for slot, ctr in enumerate(centers):
        assign[ctr] = slot
    return centers, assign


def ref_refine(labels):
    """Keep each label's longest runs (none if 1 long); fill the gaps from the longer neighbour run."""
    t = len(labels)
    runs = []  # (label, start, end exclusive)
    for i in range(t):
        if i and labels[i] == labels[i - 1]:
            runs[-1][2] = i + 1
        else:
            runs.append([labels[i], i, i + 1])
    out = list(labels)
    for lab in set(labels):
        mine = [(s, e) for ll, s, e in runs if ll == lab]
        longest = max(e - s for s, e in mine)
        for s, e in mine:
            if longest == 1 or e - s != longest:
                for i in range(s, e):
                    out[i] = None
    i = 0
    while i < t:
        if out[i] is not None:
            i += 1
            continue
        s = i
        while i < t and out[i] is None:
            i += 1
        left_len = right_len = 0
        left = out[s - 1] if s > 0 else None
        right = out[i] if i < t else None
        if left is not None:
            j = s - 1
            while j >= 0 and out[j] == left:
                left_len += 1
                j -= 1
        if right is not None:
            j = i
            while j < t and out[j] == right:
                right_len += 1
                j += 1
        if left_len > right_len:
            new = left
        elif right_len > left_len:
            new = right
        else:
            new = left if left is not None else (right if right is not None else 0)
        for j in range(s, i):
            out[j] = new
    return out


def ref_merge(x, positions, ratio, k, noise):
    if len(positions) <= 14:
        return list(positions), [x[i] for i in range(len(positions))]
    num = int(len(positions) * ratio)
    centers, assign = ref_dpc(x, num, k, noise)
    means = [np.mean([x[i] for i in range(len(positions)) if assign[i] == s], axis=0) for s in range(num)]
    return [positions[c] for c in centers], means


def ref_prunevid(f, seg_ratio=0.25, tau=0.8, ratio=0.5, k=7, t_noise=None, s_noise=None, spatial_k=None):
    t, n, d = f.shape
    temporal_k, k = k, k if spatial_k is None else spatial_k
    t_noise = np.zeros(t) if t_noise is None else t_noise
    s_noise = np.zeros((t, n)) if s_noise is None else s_noise
    _, labels = ref_dpc(f.mean(axis=1), int(t * seg_ratio), temporal_k, t_noise)
    labels = ref_refine(labels)
    lengths = []
    for i in range(t):
        if i and labels[i] == labels[i - 1]:
            lengths[-1] += 1
        else:
            lengths.append(1)
    kept, tokens, rows, s = [], [], [], 0
    for w in lengths:
        static = []
        for i in range(n):
            if w > 1:
                total = sum(vector_cos(f[a, i], f[b, i]) for a in range(s, s + w) for b in range(s, s + w))
                if (total - w) / (w * (w - 1)) > tau:
                    static.append(i)
        dynamic = [i for i in range(n) if i not in set(static)]
        st = np.array([np.mean([f[a, i] for a in range(s, s + w)], axis=0) for i in static]).reshape(len(static), d)
        pos, tok = ref_merge(st, static, ratio, k, s_noise[s, static])
        kept += [s * n + p for p in pos]
        tokens += tok
        n_static, n_dyn = len(pos), 0
        for a in range(s, s + w):
            pos, tok = ref_merge(f[a, dynamic].reshape(len(dynamic), d), dynamic, ratio, k, s_noise[a, dynamic])
            kept += [a * n + p for p in pos]
            tokens += tok
            n_dyn += len(pos)
        rows.append((w, n_static, n_dyn))
        s += w
    return kept, np.array(tokens).reshape(len(kept), d), rows


def ref_llm(attn, rows, alpha=0.4):
    h, q, v = attn.shape
    score = [max(float(attn[a, b, i]) for a in range(h) for b in range(q)) for i in range(v)]

    def top(lo, hi, count):
        return sorted(range(lo, hi), key=lambda i: (-score[i], i))[:count]

    kept, start = [], 0
    for w, s, dyn in rows:
        kept += top(start, start + s, int(s * alpha))
        per = dyn // w
        for f in range(w):
            lo = start + s + f * per
            kept += top(lo, lo + per, int(per * alpha))
        start += s + dyn
    return sorted(kept)


# ---- inputs ----


def clip(gen, shots=(4, 5), n=729, d=128, static=400, noise=0.3):
    """Shots of frames sharing a scene: `static` positions barely change inside a shot, the rest move."""
    out = []
    for length in shots:
        scene = torch.randn(n, d, generator=gen, dtype=torch.float64)
        for _ in range(length):
            frame = scene + noise * torch.randn(n, d, generator=gen, dtype=torch.float64)
            frame[static:] = torch.randn(n - static, d, generator=gen, dtype=torch.float64)
            out.append(frame)
    return torch.stack(out)


def check(x, **kw):
    kept, tokens, segments = prunevid_select(x, **kw)
    rkw = dict(
        seg_ratio=kw.get("temporal_segment_ratio", 0.25),
        tau=kw.get("tau", 0.8),
        ratio=kw.get("cluster_ratio", 0.5),
        k=kw.get("k", 7),
        spatial_k=kw.get("spatial_k"),
    )
    noise = {}
    if kw.get("temporal_noise") is not None:
        noise["t_noise"] = kw["temporal_noise"].numpy()
    if kw.get("spatial_noise") is not None:
        noise["s_noise"] = kw["spatial_noise"].numpy()
    ref_kept, ref_tokens, rows = ref_prunevid(x.numpy(), **rkw, **noise)
    assert kept.dtype == torch.long and segments.dtype == torch.long
    assert kept.tolist() == ref_kept
    assert segments.tolist() == [list(r) for r in rows]
    assert tokens.shape == ref_tokens.shape and np.abs(tokens.numpy() - ref_tokens).max(initial=0) <= 1e-12
    return kept, tokens, segments


@pytest.fixture(scope="module")
def clip9():
    return clip(torch.Generator().manual_seed(5), shots=(4, 5))


# ---- prunevid_select ----


@pytest.mark.slow
def test_select_streamvln_clip_matches_reference(clip9):
    kept, tokens, segments = check(clip9)
    assert segments[:, 0].tolist() == [4, 5]  # the two shots
    assert len(set(kept.tolist())) == kept.numel()


@pytest.mark.slow
def test_select_streamvln_clip_with_noise(clip9):
    gen = torch.Generator().manual_seed(3)
    tn = torch.rand(9, generator=gen, dtype=torch.float64) * 1e-6
    sn = torch.rand(9, 729, generator=gen, dtype=torch.float64) * 1e-6
    check(clip9, temporal_noise=tn, spatial_noise=sn)


def test_select_eight_frames_small_dims(gen):
    x = clip(gen, shots=(3, 5), n=144, d=32, static=80)
    kept, tokens, segments = check(x)
    assert int(segments[:, 0].sum()) == 8
    check(x, tau=0.5, cluster_ratio=0.25)
    check(x, temporal_segment_ratio=0.5, k=3)


def test_select_static_tokens_are_frame_means_and_small_sets_unclustered(gen):
    x = clip(gen, shots=(7,), n=30, d=8, static=20, noise=0.01)
    kept, tokens, segments = check(x, temporal_segment_ratio=1 / 7)
    assert segments.tolist() == [[7, 10, 70]]  # 20 static -> 10 clusters; 10 dynamic per frame, unclustered
    dyn = tokens[10:].view(7, 10, 8)
    assert torch.equal(dyn, x[:, 20:])
    assert kept[10:].tolist() == [f * 30 + i for f in range(7) for i in range(20, 30)]


def test_select_one_frame(gen):
    x = torch.randn(1, 40, 6, generator=gen, dtype=torch.float64)
    kept, tokens, segments = check(x, temporal_segment_ratio=1.0, k=1)
    assert segments.tolist() == [[1, 0, 20]]  # W = 1: no static token; 40 dynamic -> 20 clusters


def test_select_every_frame_its_own_cluster_gives_one_segment(gen):
    x = torch.randn(7, 20, 6, generator=gen, dtype=torch.float64)
    x[3:] += 5.0 * torch.randn(1, 1, 6, generator=gen, dtype=torch.float64)
    kept, tokens, segments = check(x, temporal_segment_ratio=1.0, k=1)
    assert segments[:, 0].tolist() == [7]  # upstream quirk: runs of length 1 are all refined away, into label 0


def test_select_duplicate_frames_all_static_ties(gen):
    frame = torch.randn(1, 60, 8, generator=gen, dtype=torch.float64)
    x = frame.expand(7, -1, -1).contiguous()
    kept, tokens, segments = check(x, temporal_segment_ratio=1 / 7)
    assert segments.tolist() == [[7, 30, 0]]
    pooled = torch.randn(3, 8, generator=gen, dtype=torch.float64)[torch.randint(0, 3, (60,), generator=gen)]
    y = pooled.expand(7, -1, -1).contiguous()  # duplicated tokens: exact density and score ties
    check(y, temporal_segment_ratio=1 / 7)
    check(y, temporal_segment_ratio=2 / 7)


def test_select_zero_vectors(gen):
    x = clip(gen, shots=(4, 4), n=50, d=8, static=30)
    x[:, :5] = 0.0  # zero tokens: cosine 0, so sim = -1 / (W - 1) < tau: dynamic
    x[2, 40:] = 0.0
    kept, tokens, segments = check(x)
    assert all(int(i) % 50 >= 5 for i in kept[: int(segments[0, 1])])


@pytest.mark.parametrize("t", [7, 8, 9, 12])
def test_select_frame_counts(gen, t):
    x = clip(gen, shots=(t // 2, t - t // 2), n=40, d=8, static=25)
    check(x)
    check(x, cluster_ratio=1 / 15)
    check(x, cluster_ratio=1.0)


def test_select_refine_rules(gen):
    # exercised through prunevid_select by frames of 3 alternating scenes
    scenes = torch.randn(3, 16, 4, generator=gen, dtype=torch.float64) * 3
    order = [0, 0, 1, 0, 2, 2, 2, 1, 1]
    x = scenes[order] + 0.01 * torch.randn(9, 16, 4, generator=gen, dtype=torch.float64)
    kept, tokens, segments = check(x, temporal_segment_ratio=1 / 3, k=3)
    assert int(segments[:, 0].sum()) == 9


def test_refine_reference_cases():
    from pruners.prunevid import _refine_labels

    cases = {
        (0, 0, 1, 0, 2, 2, 2, 1, 1): [0, 0, 2, 2, 2, 2, 2, 1, 1],  # a 2-long gap joins the longer right run
        (0, 1, 0, 1): [0, 0, 0, 0],  # every run has length 1: all gaps, no neighbour -> 0
        (1, 1, 0, 2, 2, 2): [1, 1, 2, 2, 2, 2],  # the longer neighbour wins
        (1, 1, 0, 2, 2): [1, 1, 1, 2, 2],  # tie: left
        (3, 3, 1, 3, 3): [3, 3, 3, 3, 3],  # both longest runs of 3 survive
        (0, 1, 1): [1, 1, 1],
    }
    for labels, expected in cases.items():
        assert _refine_labels(list(labels)) == expected == ref_refine(list(labels))
    rng = np.random.default_rng(0)
    for _ in range(300):
        labels = rng.integers(0, 3, int(rng.integers(1, 12))).tolist()
        assert _refine_labels(labels) == ref_refine(labels)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_select_low_precision_inputs(gen, dtype):
    x = clip(gen, shots=(4, 4), n=40, d=8, static=25).to(dtype)
    kept, tokens, segments = prunevid_select(x)
    assert tokens.dtype == dtype and kept.dtype == torch.long
    assert kept.tolist() == ref_prunevid(x.double().numpy())[0]


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(features=[[[1.0]]]), "features"),
        (dict(features=torch.ones(8, 5)), "features"),
        (dict(features=torch.ones(1, 8, 5, 3)), "features"),
        (dict(features=torch.ones(8, 5, 3, dtype=torch.long)), "features"),
        (dict(features=torch.full((8, 5, 3), float("nan"))), "features"),
        (dict(temporal_segment_ratio=0.0), "temporal_segment_ratio"),
        (dict(temporal_segment_ratio=0.1), "temporal_segment_ratio"),  # int(8 * 0.1) = 0 clusters
        (dict(temporal_segment_ratio=1.5), "temporal_segment_ratio"),
        (dict(tau=2.0), "tau"),
        (dict(tau="0.8"), "tau"),
        (dict(cluster_ratio=0.05), "cluster_ratio"),
        (dict(cluster_ratio=1.01), "cluster_ratio"),
        (dict(k=0), "k"),
        (dict(k=9), "k"),  # more than T = 8 frames
        (dict(k=7.0), "k"),
        (dict(temporal_noise=torch.zeros(7)), "temporal_noise"),
        (dict(temporal_noise=[0.0] * 8), "temporal_noise"),
        (dict(spatial_noise=torch.zeros(8, 4)), "spatial_noise"),
        (dict(spatial_noise=torch.full((8, 5), float("inf"))), "spatial_noise"),
    ],
)
def test_select_bad_input_names_argument(kwargs, name):
    args = dict(features=torch.rand(8, 5, 3))
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        prunevid_select(**args)


def test_select_too_few_frames_raises():
    with pytest.raises(ValueError, match=r"k must be an int in \[1, 6\]"):
        prunevid_select(torch.rand(6, 5, 3))


# ---- prunevid_llm_select ----


@pytest.mark.parametrize("alpha", [0.4, 0.0, 1.0, 0.25])
def test_llm_select_matches_reference(gen, alpha):
    rows = [(4, 120, 4 * 150), (5, 90, 5 * 160), (1, 0, 200)]
    v = sum(s + d for _, s, d in rows)
    attn = torch.rand(8, 30, v, generator=gen, dtype=torch.float64)
    got = prunevid_llm_select(attn, torch.tensor(rows), alpha)
    assert got.dtype == torch.long and got.tolist() == ref_llm(attn.numpy(), rows, alpha)
    expected = sum(int(s * alpha) + w * int(d // w * alpha) for w, s, d in rows)
    assert got.numel() == expected


def test_llm_select_after_prunevid_select(gen):
    x = clip(gen, shots=(3, 5), n=144, d=32, static=80)
    kept, tokens, segments = prunevid_select(x)
    attn = torch.rand(4, 12, kept.numel(), generator=gen, dtype=torch.float64).softmax(-1)
    got = prunevid_llm_select(attn, segments)
    assert got.tolist() == ref_llm(attn.numpy(), segments.tolist())
    assert kept[got].numel() == got.numel()


def test_llm_select_ties_lowest_position():
    rows = [(2, 10, 2 * 10)]
    attn = torch.ones(2, 3, 30, dtype=torch.float64)
    got = prunevid_llm_select(attn, torch.tensor(rows), 0.4)
    assert got.tolist() == [0, 1, 2, 3, 10, 11, 12, 13, 20, 21, 22, 23]
    pooled = torch.randint(0, 2, (2, 3, 30)).to(torch.float64)
    assert prunevid_llm_select(pooled, torch.tensor(rows), 0.5).tolist() == ref_llm(pooled.numpy(), rows, 0.5)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(attention=torch.ones(3, 10)), "attention"),
        (dict(attention=torch.ones(3, 2, 10, dtype=torch.int64)), "attention"),
        (dict(attention=torch.full((3, 2, 10), float("nan"))), "attention"),
        (dict(segments=[[1, 4, 6]]), "segments"),
        (dict(segments=torch.tensor([[1.0, 4.0, 6.0]])), "segments"),
        (dict(segments=torch.tensor([1, 4, 6])), "segments"),
        (dict(segments=torch.tensor([[1, 4, 5]])), "segments"),  # sums to 9, V = 10
        (dict(segments=torch.tensor([[4, 4, 6]])), "segments"),  # 6 dynamic not divisible by 4 frames
        (dict(segments=torch.tensor([[0, 4, 6]])), "segments"),
        (dict(alpha=-0.1), "alpha"),
        (dict(alpha=1.5), "alpha"),
        (dict(alpha=None), "alpha"),
    ],
)
def test_llm_select_bad_input_names_argument(kwargs, name):
    args = dict(attention=torch.rand(3, 2, 10), segments=torch.tensor([[2, 4, 6]]))
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        prunevid_llm_select(**args)


@pytest.mark.parametrize("t, k", [(1, 1), (3, 3), (5, 2)])
def test_short_clips_keep_the_token_sets_k_apart_from_the_temporal_k(gen, t, k):
    x = torch.randn(t, 30, 6, generator=gen, dtype=torch.float64)
    x[1:] = x[0] + 0.01 * torch.randn(t - 1, 30, 6, generator=gen, dtype=torch.float64)  # static positions
    kw = dict(temporal_segment_ratio=1.0, cluster_ratio=0.3, k=k)
    kept7 = check(x, spatial_k=7, **kw)[0]
    assert torch.equal(check(x, spatial_k=None, **kw)[0], prunevid_select(x, **kw)[0])
    if t == 1:  # k = 1 makes every density equal: the first tokens become the centers, spatial_k = 7 does not
        assert prunevid_select(x, **kw)[0].tolist() == list(range(9)) and kept7.tolist() != list(range(9))
    with pytest.raises(ValueError, match="spatial_k"):
        prunevid_select(x, spatial_k=16, **kw)

"""MustDrop's spatial window merge, key token set and prefill filter against float64 references from the contract."""

import math

import numpy as np
import pytest
import torch
from references import vector_cos

from pruners.mustdrop import mustdrop_key_set, mustdrop_prefill_select, mustdrop_spatial_merge

# ---- references: numpy, float64, plain loops, written from docs/contracts_video_methods.md ----


def ref_windows(h, w, ws_h, ws_w):
    """Token indices of each window, windows row-major, slots row-major inside a window."""
    out = []
    for gi in range(h // ws_h):
        for gj in range(w // ws_w):
            out.append([(gi * ws_h + a) * w + gj * ws_w + b for a in range(ws_h) for b in range(ws_w)])
    return out


def ref_scores(x, wins):
    m = len(wins[0])
    scores = []
    for slots in wins:
        pairs = [vector_cos(x[i], x[j]) for i in slots for j in slots if i != j]
        scores.append(math.fsum(pairs) / (m * (m - 1)))
    return scores


def ref_spatial(xs, grid, window=(3, 3), threshold=0.6, keep=None):
    """xs: list of (N, D) frames (a batch) -> list of (kept indices, tokens)."""
    h, w = grid
    wins = ref_windows(h, w, *window)
    m, n = len(wins[0]), h * w
    scores = [ref_scores(x, wins) for x in xs]
    if keep is None:
        t32 = float(np.float32(threshold))  # upstream's torch.tensor(threshold) is float32
        r = min(sum(1 for s in sc if s >= t32) for sc in scores)
    else:
        r = (n - keep) // (m - 1)
    out = []
    for x, sc in zip(xs, scores):
        chosen = sorted(range(len(wins)), key=lambda i: (-sc[i], i))[:r]
        merged_tokens = {t for c in chosen for t in wins[c]}
        kept = [wins[c][-1] for c in chosen] + [t for t in range(n) if t not in merged_tokens]
        tokens = [np.sum([x[t] for t in wins[c]], axis=0) / m for c in chosen]
        tokens += [x[t] for t in range(n) if t not in merged_tokens]
        out.append((kept, np.array(tokens)))
    return out


def ref_key_set(attn, keep_rate=0.08):
    """attn (H, N) -> ceil(keep_rate N) positions by descending head-mean attention, ties lowest."""
    h, n = attn.shape
    score = [sum(float(attn[k, i]) for k in range(h)) / h for i in range(n)]
    return sorted(range(n), key=lambda i: (-score[i], i))[: math.ceil(keep_rate * n)]


def ref_prefill(attn, key_set, global_thr=1.0, individual_thr=0.0):
    hh, t, v = attn.shape
    a = [[sum(float(attn[k, q, i]) for k in range(hh)) / hh for i in range(v)] for q in range(t)]
    col = [sum(a[q][i] for q in range(t)) for i in range(v)]
    total = sum(col)
    keys = set(int(s) for s in key_set)
    kept = [
        i
        for i in range(v)
        if not (col[i] < total * global_thr and max(a[q][i] for q in range(t)) < individual_thr) or i in keys
    ]
    return kept, [p for p, i in enumerate(kept) if i in keys]


def frames(x):
    return [f.numpy() for f in x.reshape(-1, *x.shape[-2:])]


def check_spatial(x, grid=(27, 27), **kw):
    kept, tokens = mustdrop_spatial_merge(x, grid=grid, **kw)
    ref = ref_spatial(frames(x), grid, **kw)
    assert kept.dtype == torch.long
    assert kept.reshape(-1, kept.shape[-1]).tolist() == [r[0] for r in ref]
    assert np.abs(tokens.reshape(len(ref), *tokens.shape[-2:]).numpy() - np.stack([r[1] for r in ref])).max() <= 1e-12
    return kept, tokens


def smooth(gen, t, h=27, w=27, d=128):
    """Spatially smooth frames (neighbouring tokens similar), so that some windows pass the threshold."""
    coarse = torch.randn(t, h // 3 + 1, w // 3 + 1, d, generator=gen, dtype=torch.float64)
    up = coarse.repeat_interleave(3, 1).repeat_interleave(3, 2)[:, :h, :w]
    noise = torch.randn(t, h, w, d, generator=gen, dtype=torch.float64)
    scale = torch.rand(t, h // 3, 1, w // 3, 1, 1, generator=gen, dtype=torch.float64)
    scale = scale.expand(t, h // 3, 3, w // 3, 3, 1).reshape(t, h, w, 1)
    return (up + 3 * scale * noise).reshape(t, h * w, d)


@pytest.fixture(scope="module")
def clip9():
    return smooth(torch.Generator().manual_seed(11), 9)


# ---- mustdrop_spatial_merge ----


@pytest.mark.parametrize("keep, r", [(218, 63), (145, 73), (81, 81), (729, 0), (722, 0), (721, 1), (300, 53)])
def test_spatial_keep_budget_streamvln_frames(clip9, keep, r):
    kept, tokens = check_spatial(clip9, keep=keep)
    assert kept.shape == (9, 729 - 8 * r) and tokens.shape == (9, 729 - 8 * r, 128)
    assert (729 - keep) // 8 == r


def test_spatial_keep_n_is_identity(clip9):
    kept, tokens = mustdrop_spatial_merge(clip9[0], keep=729)
    assert kept.tolist() == list(range(729)) and torch.equal(tokens, clip9[0])


@pytest.mark.parametrize("threshold", [0.6, 0.8, 0.3, -1.0, 1.0])
def test_spatial_threshold_single_frame(clip9, threshold):
    check_spatial(clip9[3], threshold=threshold)


def test_spatial_threshold_counts(clip9):
    kept, _ = mustdrop_spatial_merge(clip9[3], threshold=-1.0)
    assert kept.shape == (81,)  # every window passes
    last = {(gi * 3 + 2) * 27 + gj * 3 + 2 for gi in range(9) for gj in range(9)}
    assert set(kept.tolist()) == last


def test_spatial_threshold_is_compared_in_float32_as_upstream():
    c = 0.2 + 2e-8  # tokens u, u, u, v with cos(u, v) = c: the window scores 0.5 + c / 2 = 0.6 + 1e-8 < float32(0.6)
    x = torch.tensor([[1.0, 0.0]] * 3 + [[c, math.sqrt(1 - c * c)]], dtype=torch.float64)
    assert mustdrop_spatial_merge(x, (2, 2), 0.6, grid=(2, 2))[0].tolist() == [0, 1, 2, 3]
    assert mustdrop_spatial_merge(x, (2, 2), 0.6 - 1e-7, grid=(2, 2))[0].tolist() == [3]


def test_spatial_threshold_batch_takes_min_count(clip9):
    counts = []
    for f in frames(clip9):
        counts.append(sum(s >= 0.6 for s in ref_scores(f, ref_windows(27, 27, 3, 3))))
    assert len(set(counts)) > 1 and min(counts) > 0  # the fixture exercises the batch rule
    kept, _ = check_spatial(clip9, threshold=0.6)
    assert kept.shape == (9, 729 - 8 * min(counts))
    check_spatial(clip9.reshape(3, 3, 729, 128), threshold=0.6)  # several leading dims


def test_spatial_merged_token_is_window_mean_and_rest_unchanged(gen):
    x = torch.randn(6 * 6, 5, generator=gen, dtype=torch.float64)
    kept, tokens = mustdrop_spatial_merge(x, window=(2, 2), keep=36 - 3 * 2)
    ref_kept, _ = ref_spatial([x.numpy()], (6, 6), (2, 2), keep=30)[0]
    assert kept.tolist() == ref_kept
    grid = torch.arange(36).view(6, 6)
    for pos in range(2):
        last = int(kept[pos])
        r, c = divmod(last, 6)
        window = grid[r - 1 : r + 1, c - 1 : c + 1].flatten()
        assert torch.allclose(tokens[pos], x[window].mean(0), rtol=0, atol=1e-14)
    assert torch.equal(tokens[2:], x[kept[2:]])
    assert kept[2:].tolist() == sorted(kept[2:].tolist())


def test_spatial_constant_windows_tie_to_lowest_window(gen):
    v = torch.randn(4, 16, generator=gen, dtype=torch.float64)
    x = v[torch.randint(0, 4, (12, 12), generator=gen)]  # random tokens
    const = [(0, 1), (1, 2), (2, 0), (3, 3)]
    for gi, gj in const:
        x[gi * 3 : (gi + 1) * 3, gj * 3 : (gj + 1) * 3] = v[(gi + gj) % 4]  # score exactly 1
    x = x.reshape(144, 16)
    kept, _ = mustdrop_spatial_merge(x, threshold=1.0)
    order = sorted(gi * 4 + gj for gi, gj in const)
    assert kept[:4].tolist() == [(w // 4 * 3 + 2) * 12 + w % 4 * 3 + 2 for w in order]
    check_spatial(x, grid=(12, 12), threshold=1.0)
    for keep in (144 - 8 * 4, 144 - 8 * 7, 16):
        check_spatial(x, grid=(12, 12), keep=keep)


def test_spatial_pooled_tokens_permuted_windows_tie(gen):
    v = torch.randn(3, 8, generator=gen, dtype=torch.float64)
    slots = torch.randint(0, 3, (9,), generator=gen)
    windows = torch.stack([v[slots[torch.randperm(9, generator=gen)]] for _ in range(16)])  # same multiset
    x = windows.view(4, 4, 3, 3, 8).transpose(1, 2).reshape(144, 8)
    kept, _ = mustdrop_spatial_merge(x, keep=144 - 8 * 5)
    assert kept[:5].tolist() == [(w // 4 * 3 + 2) * 12 + w % 4 * 3 + 2 for w in range(5)]  # all tie
    check_spatial(x, grid=(12, 12), keep=144 - 8 * 5)


def test_spatial_zero_vectors_and_duplicates(gen):
    x = smooth(gen, 2, d=16)
    x[0, :50] = 0.0  # zero tokens: cosine 0; an all-zero window scores 0
    x[1] = x[1, :1]  # a constant frame: every window scores 1
    for kw in (dict(keep=145), dict(keep=81), dict(threshold=0.5), dict(threshold=0.0)):
        check_spatial(x, **kw)
    kept, _ = mustdrop_spatial_merge(x[1], keep=729 - 8 * 3)
    assert kept[:3].tolist() == [2 * 27 + 2, 2 * 27 + 5, 2 * 27 + 8]  # first windows by index


@pytest.mark.parametrize(
    "grid, window, keep",
    [
        ((1, 2), (1, 2), 1),
        ((3, 3), (3, 3), 1),
        ((2, 2), (2, 2), 1),
        ((4, 6), (2, 3), 14),
        ((4, 6), (2, 3), 4),
        ((6, 4), (3, 1), 10),
        ((27, 27), (1, 3), 300),
        ((8, 8), (2, 2), 16),
    ],
)
def test_spatial_other_grids_and_smallest_budget(gen, grid, window, keep):
    x = torch.randn(grid[0] * grid[1], 6, generator=gen, dtype=torch.float64)
    kept, tokens = check_spatial(x, grid=grid, window=window, keep=keep)
    assert kept.shape == (
        grid[0] * grid[1] - ((grid[0] * grid[1] - keep) // (window[0] * window[1] - 1)) * (window[0] * window[1] - 1),
    )
    check_spatial(x, grid=grid, window=window, threshold=0.0)


def test_spatial_square_grid_inferred(gen):
    x = torch.randn(2, 36, 4, generator=gen, dtype=torch.float64)
    a = mustdrop_spatial_merge(x, keep=20)
    b = mustdrop_spatial_merge(x, keep=20, grid=(6, 6))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_spatial_low_precision_inputs(gen, dtype):
    x = torch.randint(-3, 4, (81, 8), generator=gen).to(dtype)
    kept, tokens = mustdrop_spatial_merge(x, keep=41)
    assert kept.dtype == torch.long and tokens.dtype == dtype
    ref_kept, _ = ref_spatial([x.double().numpy()], (9, 9), keep=41)[0]
    assert kept.tolist() == ref_kept


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(features=[[1.0]]), "features"),
        (dict(features=torch.ones(81, dtype=torch.float64)), "features"),
        (dict(features=torch.ones(81, 4, dtype=torch.long)), "features"),
        (dict(features=torch.ones(0, 4)), "features"),
        (dict(features=torch.full((81, 4), float("nan"))), "features"),
        (dict(features=torch.ones(80, 4)), "features"),
        (dict(grid=(9, 8)), "grid"),
        (dict(grid=(9,)), "grid"),
        (dict(grid=(9.0, 9)), "grid"),
        (dict(grid=(0, 81)), "grid"),
        (dict(window=(2, 2)), "window"),
        (dict(window=(1, 1)), "window"),
        (dict(window=(3, 0)), "window"),
        (dict(window=3), "window"),
        (dict(threshold=1.5), "threshold"),
        (dict(threshold=-2), "threshold"),
        (dict(threshold="0.6"), "threshold"),
        (dict(threshold=True), "threshold"),
        (dict(keep=8), "keep"),
        (dict(keep=82), "keep"),
        (dict(keep=0), "keep"),
        (dict(keep=10.0), "keep"),
        (dict(keep=True), "keep"),
    ],
)
def test_spatial_bad_input_names_argument(kwargs, name):
    args = dict(features=torch.ones(81, 4))
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        mustdrop_spatial_merge(**args)


def test_spatial_keep_range_message():
    with pytest.raises(ValueError, match=r"keep must be an int in \[81, 729\].*got 72"):
        mustdrop_spatial_merge(torch.ones(729, 4), keep=72)


# ---- mustdrop_key_set ----


@pytest.mark.parametrize("n, rate", [(577 - 1, 0.08), (500, 0.08), (729, 0.08), (729, 1.0), (10, 0.01), (1, 0.5)])
def test_key_set_matches_reference(gen, n, rate):
    attn = torch.rand(16, n, generator=gen, dtype=torch.float64).softmax(-1)
    got = mustdrop_key_set(attn, rate)
    assert got.dtype == torch.long and got.tolist() == ref_key_set(attn.numpy(), rate)
    assert got.shape == (math.ceil(rate * n),)


def test_key_set_ties_and_batch(gen):
    attn = torch.randint(0, 3, (2, 4, 8, 100), generator=gen).to(torch.float64)
    got = mustdrop_key_set(attn, 0.3)
    assert got.shape == (2, 4, 30)
    for i in range(2):
        for j in range(4):
            assert got[i, j].tolist() == ref_key_set(attn[i, j].numpy(), 0.3)
    flat = torch.ones(1, 576, dtype=torch.float64)
    assert mustdrop_key_set(flat).tolist() == list(range(47))  # ceil(0.08 * 576) = 47, as upstream


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(cls_attention=torch.ones(5)), "cls_attention"),
        (dict(cls_attention=[[1.0]]), "cls_attention"),
        (dict(cls_attention=torch.ones(2, 5, dtype=torch.int32)), "cls_attention"),
        (dict(cls_attention=torch.tensor([[1.0, float("inf")]])), "cls_attention"),
        (dict(keep_rate=0.0), "keep_rate"),
        (dict(keep_rate=1.5), "keep_rate"),
        (dict(keep_rate=None), "keep_rate"),
    ],
)
def test_key_set_bad_input_names_argument(kwargs, name):
    args = dict(cls_attention=torch.ones(2, 5))
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        mustdrop_key_set(**args)


# ---- mustdrop_prefill_select ----


@pytest.mark.parametrize("thr", [(0.001, 0.001), (0.0012, 0.001), (0.011, 0.01), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)])
def test_prefill_matches_reference(gen, thr):
    v = 449
    attn = torch.rand(8, 40, 600, generator=gen, dtype=torch.float64).pow(8).softmax(-1)[:, :, 100 : 100 + v]
    key = mustdrop_key_set(torch.rand(4, v, generator=gen, dtype=torch.float64))
    kept, new_key = mustdrop_prefill_select(attn, key, *thr)
    ref_kept, ref_key = ref_prefill(attn.numpy(), key.tolist(), *thr)
    assert kept.tolist() == ref_kept and new_key.tolist() == ref_key
    assert kept[new_key].tolist() == sorted(key.tolist())  # key tokens always kept


def test_prefill_defaults_keep_everything(gen):
    attn = torch.rand(4, 10, 30, generator=gen, dtype=torch.float64)
    kept, key = mustdrop_prefill_select(attn, torch.tensor([5, 2]))
    assert kept.tolist() == list(range(30)) and key.tolist() == [2, 5]


def test_prefill_drops_everything_but_keys(gen):
    attn = torch.rand(4, 10, 30, generator=gen, dtype=torch.float64)
    kept, key = mustdrop_prefill_select(attn, torch.tensor([7]), 2.0, 2.0)
    assert kept.tolist() == [7] and key.tolist() == [0] and key.dim() == 1  # one-token key set stays 1-D
    kept, key = mustdrop_prefill_select(attn, torch.tensor([], dtype=torch.long), 2.0, 2.0)
    assert kept.tolist() == [] and key.tolist() == []
    kept2, key2 = mustdrop_prefill_select(attn[:, :, kept.tolist() or [0]], torch.tensor([0]), 2.0, 2.0)
    assert kept2.tolist() == [0] and key2.tolist() == [0]


def test_prefill_stages_compose_and_ties(gen):
    attn = torch.randint(0, 4, (2, 6, 50), generator=gen).to(torch.float64) / 100
    key = torch.tensor([3, 3, 40])  # duplicates: the set
    kept, new_key = mustdrop_prefill_select(attn, key, 0.02, 0.03)
    ref_kept, ref_key = ref_prefill(attn.numpy(), [3, 40], 0.02, 0.03)
    assert kept.tolist() == ref_kept and new_key.tolist() == ref_key
    second = attn[:, :, kept]
    kept2, key2 = mustdrop_prefill_select(second, new_key, 0.03, 0.035)
    ref2 = ref_prefill(second.numpy(), new_key.tolist(), 0.03, 0.035)
    assert kept2.tolist() == ref2[0] and key2.tolist() == ref2[1]
    assert set(kept[kept2][key2].tolist()) == {3, 40}


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(attention=torch.ones(3, 4)), "attention"),
        (dict(attention=torch.ones(1, 3, 4, 5)), "attention"),
        (dict(attention=torch.ones(3, 4, 5, dtype=torch.long)), "attention"),
        (dict(attention=torch.full((3, 4, 5), float("nan"))), "attention"),
        (dict(key_set=[1, 2]), "key_set"),
        (dict(key_set=torch.tensor([1.0])), "key_set"),
        (dict(key_set=torch.tensor([[1]])), "key_set"),
        (dict(key_set=torch.tensor([5])), "key_set"),
        (dict(key_set=torch.tensor([-1])), "key_set"),
        (dict(global_thr=-0.1), "global_thr"),
        (dict(global_thr="1"), "global_thr"),
        (dict(individual_thr=-1.0), "individual_thr"),
        (dict(individual_thr=float("nan")), "individual_thr"),
    ],
)
def test_prefill_bad_input_names_argument(kwargs, name):
    args = dict(attention=torch.rand(3, 4, 5), key_set=torch.tensor([0]))
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        mustdrop_prefill_select(**args)

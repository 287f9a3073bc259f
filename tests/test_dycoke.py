"""DyCoke's temporal merging and KV-cache selection against float64 references written from the contract."""

import numpy as np
import pytest
import torch
from references import vector_cos

from pruners.dycoke import dycoke_kv_select, dycoke_ttm


def ref_ttm(x, merging_ratio=0.7, keep=None):
    """x (T, N, D) numpy -> flat kept indices, per the contract, with plain loops."""
    t, n, _ = x.shape
    if keep is None:
        keep = int((1 - merging_ratio) * n)

    def prune(frame, reference):
        c = [vector_cos(x[frame, j], x[reference, j]) for j in range(n)]
        return sorted(range(n), key=lambda j: (c[j], j))[:keep]

    tokens = {f: list(range(n)) for f in range(t - t % 2)}
    for i in range(0, t - 1, 2):
        tokens[i + 1] = prune(i + 1, i)
    for i in range(0, t - 4, 4):
        tokens[i + 2] = prune(i + 2, i)
    return [f * n + j for f in sorted(tokens) for j in tokens[f]]


def ref_kv(a, prev, ratio=0.8, threshold=0.9):
    if prev is not None and vector_cos(a, prev) >= threshold:
        return None
    k = int(len(a) * (1 - ratio))
    order = sorted(range(len(a)), key=lambda i: (-float(a[i]), i))
    return sorted(order[:k])


def rand(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


@pytest.fixture(scope="module")
def clip9():
    return torch.randn(9, 729, 1152, generator=torch.Generator().manual_seed(7), dtype=torch.float64)


# --- dycoke_ttm ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "t, ratio, keep, length",
    [
        (8, 0.7, 218, 3 * 729 + 5 * 218),  # pruned 1, 2, 3, 5, 7
        (8, 0.9, 72, 3 * 729 + 5 * 72),
        (9, 0.7, 218, 2 * 729 + 6 * 218),  # pruned 1, 2, 3, 5, 6, 7; frame 8 dropped
        (9, 0.8, 145, 2 * 729 + 6 * 145),
    ],
)
def test_ttm_matches_reference_streamvln_shape(clip9, t, ratio, keep, length):
    x = clip9[:t]
    got = dycoke_ttm(x, ratio)
    assert got.dtype == torch.long and got.shape == (length,)
    assert got.tolist() == ref_ttm(x.numpy(), ratio)
    assert int((1 - ratio) * 729) == keep


def test_ttm_budget_mapping():
    x = torch.ones(5, 729, 2, dtype=torch.float64)
    for ratio, keep in [(0.7, 218), (0.8, 145), (0.9, 72), (0.0, 729), (1.0, 0)]:
        assert dycoke_ttm(x, ratio).numel() == 729 + 3 * keep  # frame 0 kept; 1, 2, 3 pruned; 4 dropped


def test_ttm_frame_layout_t8_pass2_quirk(gen):
    n = 20
    x = rand(gen, 8, n, 6)
    got = dycoke_ttm(x, 0.5).tolist()
    frames = [i // n for i in got]
    assert frames == sorted(frames)
    counts = [frames.count(f) for f in range(8)]
    assert counts == [n, 10, 10, 10, n, 10, n, 10]  # frame 6 is not pruned with T = 8
    assert [i % n for i in got if i // n == 6] == list(range(n))
    c2 = torch.nn.functional.cosine_similarity(x[2], x[0], dim=-1)  # frame 2 against frame 0
    assert [i % n for i in got if i // n == 2] == torch.sort(c2, stable=True).indices[:10].tolist()
    c3 = torch.nn.functional.cosine_similarity(x[3], x[2], dim=-1)  # frame 3 against the original frame 2
    assert [i % n for i in got if i // n == 3] == torch.sort(c3, stable=True).indices[:10].tolist()
    assert got == ref_ttm(x.numpy(), 0.5)


@pytest.mark.parametrize("t", [5, 6, 7, 10, 12, 13, 17])
def test_ttm_matches_reference_other_lengths(gen, t):
    x = rand(gen, t, 30, 8)
    got = dycoke_ttm(x, 0.6)
    assert got.tolist() == ref_ttm(x.numpy(), 0.6)
    assert int(got.max()) < (t - t % 2) * 30  # odd T: the last frame is dropped


def test_ttm_smallest_t_and_odd_t(gen):
    x = rand(gen, 5, 12, 4)
    got = dycoke_ttm(x, keep=3).tolist()
    assert [i // 12 for i in got] == [0] * 12 + [1] * 3 + [2] * 3 + [3] * 3  # frame 4 dropped
    assert got == ref_ttm(x.numpy(), keep=3)
    for t in (4, 3, 1):
        with pytest.raises(ValueError, match="features.*T = %d" % t):
            dycoke_ttm(rand(gen, t, 12, 4))


def test_ttm_duplicated_frames_tie_to_lowest_index(gen):
    x = rand(gen, 1, 729, 1152).expand(9, -1, -1).contiguous()
    got = dycoke_ttm(x, 0.7)
    pruned = list(range(218))
    expected = [f * 729 + j for f in range(8) for j in (range(729) if f in (0, 4) else pruned)]
    assert got.tolist() == expected == ref_ttm(x.numpy(), 0.7)


def test_ttm_near_duplicate_frame_keeps_the_changed_tokens(gen):
    x = rand(gen, 1, 50, 16).repeat(6, 1, 1)
    changed = torch.tensor([41, 3, 17])
    x[1, changed] = rand(gen, 3, 16)
    got = dycoke_ttm(x, keep=5).tolist()
    frame1 = [i - 50 for i in got if i // 50 == 1]
    assert set(frame1[:3]) == set(changed.tolist()) and frame1[3:] == [0, 1]  # then ties by index
    assert got == ref_ttm(x.numpy(), keep=5)


def test_ttm_zero_vectors_and_pooled_ties(gen):
    pool = rand(gen, 3, 8)
    x = pool[torch.randint(0, 3, (7, 40), generator=gen)]  # few distinct (f_i, g_i) pairs: exact ties
    x[torch.rand(7, 40, generator=gen) < 0.2] = 0.0  # zero tokens: cosine 0
    x[:, 5] = 0.0
    for keep in (1, 7, 20, 39, 40):
        assert dycoke_ttm(x, keep=keep).tolist() == ref_ttm(x.numpy(), keep=keep)


def test_ttm_keep_override(gen):
    x = rand(gen, 6, 25, 5)
    assert dycoke_ttm(x, 0.9, keep=20).tolist() == ref_ttm(x.numpy(), keep=20)
    full = dycoke_ttm(x, keep=25)  # pruned frames become permutations of 0..N-1
    assert full.numel() == 6 * 25 and sorted((full // 25 * 25 + full % 25).tolist()) == list(range(150))
    assert full.tolist() == ref_ttm(x.numpy(), keep=25)
    assert dycoke_ttm(x, keep=1).tolist() == ref_ttm(x.numpy(), keep=1)
    assert dycoke_ttm(x, keep=torch.tensor(4)).tolist() == ref_ttm(x.numpy(), keep=4)
    assert dycoke_ttm(x, keep=0).tolist() == list(range(25)) + list(range(100, 125))  # frames 0 and 4


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_ttm_low_precision_inputs(gen, dtype):
    x = rand(gen, 6, 40, 16).to(dtype)
    got = dycoke_ttm(x, 0.5)
    assert got.dtype == torch.long
    assert got.tolist() == ref_ttm(x.double().numpy(), 0.5)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(features=[[[1.0]]]), "features"),
        (dict(features=torch.ones(5, 4, 3, dtype=torch.long)), "features"),
        (dict(features=torch.ones(5, 4)), "features"),
        (dict(features=torch.ones(2, 5, 4, 3)), "features"),
        (dict(features=torch.ones(5, 0, 3)), "features"),
        (dict(features=torch.full((5, 4, 3), float("nan"))), "features"),
        (dict(features=torch.ones(4, 4, 3)), "features"),
        (dict(merging_ratio=-0.1), "merging_ratio"),
        (dict(merging_ratio=1.5), "merging_ratio"),
        (dict(merging_ratio="0.7"), "merging_ratio"),
        (dict(keep=-1), "keep"),
        (dict(keep=5), "keep"),
        (dict(keep=2.0), "keep"),
        (dict(keep=True), "keep"),
    ],
)
def test_ttm_bad_input_names_argument(kwargs, name):
    args = dict(features=torch.ones(5, 4, 3))
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        dycoke_ttm(**args)


# --- dycoke_kv_select ---------------------------------------------------------------------------


@pytest.mark.parametrize("v, ratio", [(2766, 0.8), (729, 0.8), (729, 0.7), (3277, 0.9)])
def test_kv_first_step_topk_matches_reference(gen, v, ratio):
    a = torch.rand(v, generator=gen, dtype=torch.float64).softmax(0)
    got = dycoke_kv_select(a, None, ratio)
    assert got.dtype == torch.long and got.shape == (int(v * (1 - ratio)),)
    assert got.tolist() == ref_kv(a.numpy(), None, ratio)


def test_kv_reuses_selection_at_or_above_threshold(gen):
    a = torch.rand(729, generator=gen, dtype=torch.float64)
    assert dycoke_kv_select(a, a.clone()) is None
    assert dycoke_kv_select(a, 3 * a, threshold=1.0) is None  # cosine exactly 1
    near = a + 1e-3 * torch.rand(729, generator=gen, dtype=torch.float64)
    assert vector_cos(a.numpy(), near.numpy()) >= 0.9 and dycoke_kv_select(a, near) is None


def test_kv_exactly_at_threshold():
    a = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    b = torch.ones(4, dtype=torch.float64)  # cos(a, b) = 0.5 exactly
    assert dycoke_kv_select(a, b, 0.5, threshold=0.5) is None
    above = float(np.nextafter(0.5, 1.0))
    assert dycoke_kv_select(a, b, 0.5, threshold=above).tolist() == [0, 1] == ref_kv(a.numpy(), b.numpy(), 0.5, above)


def test_kv_below_threshold_returns_topk(gen):
    a = torch.rand(2766, generator=gen, dtype=torch.float64)
    b = torch.rand(2766, generator=gen, dtype=torch.float64)
    assert vector_cos(a.numpy(), b.numpy()) < 0.9
    got = dycoke_kv_select(a, b)
    assert got is not None and got.tolist() == ref_kv(a.numpy(), b.numpy())
    assert got.tolist() == sorted(torch.topk(a, 553).indices.tolist())


def test_kv_ties_and_zero_vectors(gen):
    flat = torch.full((729,), 1 / 729, dtype=torch.float64)
    assert torch.equal(dycoke_kv_select(flat), torch.arange(145))
    zero = torch.zeros(729, dtype=torch.float64)
    assert torch.equal(dycoke_kv_select(zero, flat), torch.arange(145))  # cosine 0 < 0.9
    assert torch.equal(dycoke_kv_select(flat, zero), torch.arange(145))
    pooled = torch.randint(0, 3, (500,), generator=gen).to(torch.float64)
    prev = torch.randint(0, 3, (500,), generator=gen).to(torch.float64)
    assert dycoke_kv_select(pooled, prev, 0.5).tolist() == ref_kv(pooled.numpy(), prev.numpy(), 0.5)


def test_kv_count_mapping(gen):
    a = torch.rand(729, generator=gen, dtype=torch.float64)
    assert dycoke_kv_select(a, ratio=0.0).tolist() == list(range(729))
    assert dycoke_kv_select(a, ratio=1.0).shape == (0,)
    assert dycoke_kv_select(a[:1], ratio=0.5).shape == (0,)
    assert dycoke_kv_select(a[:10], ratio=0.85).tolist() == [int(a[:10].argmax())]
    assert dycoke_kv_select(a[:10], ratio=0.9).shape == (0,)  # int(10 * (1 - 0.9)) = 0, as upstream


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_kv_low_precision_inputs(gen, dtype):
    a = (torch.randint(0, 16, (300,), generator=gen) / 16).to(dtype)
    got = dycoke_kv_select(a, torch.ones(300, dtype=dtype), 0.8)
    assert got.dtype == torch.long
    assert got.tolist() == ref_kv(a.double().numpy(), np.ones(300), 0.8)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(attention=[0.1, 0.2]), "attention"),
        (dict(attention=torch.ones(2, 5)), "attention"),
        (dict(attention=torch.ones(5, dtype=torch.long)), "attention"),
        (dict(attention=torch.ones(0)), "attention"),
        (dict(attention=torch.tensor([0.1, float("nan"), 0.2, 0.3, 0.4])), "attention"),
        (dict(previous=torch.ones(4)), "previous"),
        (dict(previous=torch.ones(1, 5)), "previous"),
        (dict(previous=[1.0] * 5), "previous"),
        (dict(previous=torch.tensor([0.1, float("inf"), 0.2, 0.3, 0.4])), "previous"),
        (dict(ratio=-0.5), "ratio"),
        (dict(ratio=2.0), "ratio"),
        (dict(ratio=None), "ratio"),
        (dict(threshold=1.1), "threshold"),
        (dict(threshold=-0.1), "threshold"),
    ],
)
def test_kv_bad_input_names_argument(kwargs, name):
    args = dict(attention=torch.rand(5), previous=torch.rand(5))
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        dycoke_kv_select(**args)

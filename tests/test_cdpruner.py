"""CDPruner's relevance and conditional-DPP greedy selection against an independent float64 reference."""

import math

import numpy as np
import pytest
import torch

from pruners._common import normalize
from pruners.cdpruner import _dpp_greedy, cdpruner_dpp_select, cdpruner_relevance, cdpruner_select

EPS = np.finfo(np.float64).eps


# ---- reference: numpy, float64, plain loops over greedy steps and candidates, from the contract ----


def ref_cos(a, b):
    """cos(a_i, b_j), 0 when either vector is zero."""
    out = np.zeros((len(a), len(b)))
    for i in range(len(a)):
        for j in range(len(b)):
            na, nb = np.linalg.norm(a[i]), np.linalg.norm(b[j])
            if na > 0 and nb > 0:
                out[i, j] = a[i] @ b[j] / (na * nb)
    return out


def ref_relevance(img, txt):
    """r_i = -mean_m cos(img_i, txt_m), then (r - min + 1e-6) / (max - min); 1 when max = min."""
    img, txt = np.asarray(img, np.float64), np.asarray(txt, np.float64)
    raw = np.array([-np.mean(row) for row in ref_cos(img, txt)])
    lo, hi = raw.min(), raw.max()
    return np.ones(len(raw)) if hi == lo else (raw - lo + 1e-6) / (hi - lo)


def ref_first_near_max(values, candidates, tie):
    best = max(values[i] for i in candidates)
    return min(i for i in candidates if values[i] >= best - tie)


def ref_dpp(feat, rel, k):
    """Chen et al.'s fast greedy MAP on L = diag(r) S diag(r), with the documented tie and rank rules."""
    feat, rel = np.asarray(feat, np.float64), np.asarray(rel, np.float64)
    n = len(feat)
    norms = np.linalg.norm(feat, axis=1)
    unit = np.zeros_like(feat)
    unit[norms > 0] = feat[norms > 0] / norms[norms > 0, None]
    sim = unit @ unit.T
    np.fill_diagonal(sim, (norms > 0).astype(np.float64))
    kernel = rel[:, None] * sim * rel[None, :]
    diag = np.diag(kernel).copy()
    tie, floor = 64 * EPS * diag.max(), math.sqrt(EPS) * diag
    d2, cs, picked = diag.copy(), [], []
    for _ in range(k):
        taken = set(picked)
        cand = [i for i in range(n) if i not in taken]
        gain = {i: d2[i] if d2[i] > floor[i] else -1.0 for i in cand}
        if max(gain.values()) > 0:
            j = ref_first_near_max(gain, [i for i in cand if gain[i] > 0], tie)
            past = np.array(cs).reshape(len(cs), n)  # (t, N) the c_t
            e = np.zeros(n)
            for i in range(n):
                e[i] = (kernel[j, i] - past[:, j] @ past[:, i]) / math.sqrt(d2[j])
            cs.append(e)
            d2 = d2 - e**2
        else:
            j = ref_first_near_max(diag, cand, tie)
        picked.append(j)
    return picked


def ref_cdpruner(feat, img, txt, k):
    return ref_dpp(feat, ref_relevance(img, txt), k)


def rand(gen, *shape, dtype=torch.float64):
    return torch.randn(*shape, generator=gen, dtype=dtype)


def np64(*tensors):
    return [t.double().numpy() for t in tensors]


# ---- relevance ----


@pytest.mark.parametrize("m", [1, 2])
def test_relevance_matches_reference(gen, m):
    img, txt = rand(gen, 729, 64), rand(gen, m, 64)
    got = cdpruner_relevance(img, txt)
    want = ref_relevance(*np64(img, txt))
    assert got.dtype == torch.float64 and got.shape == (729,)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=0)
    raw = -ref_cos(*np64(img, txt)).mean(axis=1)
    span = raw.max() - raw.min()
    assert math.isclose(float(got.min()), 1e-6 / span, rel_tol=1e-9)
    assert math.isclose(float(got.max()), 1 + 1e-6 / span, rel_tol=1e-12)


def test_relevance_minus_sign_least_relevant_is_most_similar(gen):
    txt = rand(gen, 1, 16)
    img = rand(gen, 20, 16)
    img[7] = 3.0 * txt[0]  # cos 1 with the instruction: the lowest relevance (upstream's sign)
    img[11] = -txt[0]  # cos -1: the highest
    r = cdpruner_relevance(img, txt)
    assert int(r.argmin()) == 7 and int(r.argmax()) == 11


def test_relevance_min_max_per_sample(gen):
    img, txt = rand(gen, 2, 50, 8), rand(gen, 2, 2, 8)
    got = cdpruner_relevance(img, txt)
    for b in range(2):
        np.testing.assert_allclose(got[b].numpy(), ref_relevance(*np64(img[b], txt[b])), rtol=1e-12)
    # whole-batch min-max (upstream) would differ: each sample reaches its own min and max
    spans = [float(r.max() - r.min()) for r in got]
    assert all(math.isclose(s, 1.0, rel_tol=1e-12) for s in spans)


def test_relevance_constant_zero_vectors_and_dtypes(gen):
    txt = rand(gen, 2, 8)
    same = rand(gen, 1, 8).expand(6, 8)
    assert torch.equal(cdpruner_relevance(same, txt), torch.ones(6, dtype=torch.float64))
    img = rand(gen, 6, 8)
    img[2] = 0.0  # cosine 0 with the text: raw relevance 0, no NaN
    got = cdpruner_relevance(img, txt)
    np.testing.assert_allclose(got.numpy(), ref_relevance(*np64(img, txt)), rtol=1e-12)
    half = cdpruner_relevance(img.half(), txt.bfloat16())
    assert half.dtype == torch.float32 and torch.isfinite(half).all()


# ---- selection against the reference ----


@pytest.mark.parametrize("k, m", [(218, 1), (146, 2), (72, 2)])
def test_select_matches_reference_streamvln_shapes(gen, k, m):
    f, img, txt = rand(gen, 729, 1152), rand(gen, 729, 64), rand(gen, m, 64)
    got = cdpruner_select(f, img, txt, k)
    assert got.dtype == torch.long and got.shape == (k,)
    assert got.tolist() == ref_cdpruner(*np64(f, img, txt), k)


@pytest.mark.parametrize("method", ["kernel", "factor"])
@pytest.mark.parametrize("structured", [False, True])
def test_update_paths_pick_identically(gen, method, structured):
    f = rand(gen, 2, 300, 32)
    if structured:  # low rank plus a shared offset: high, uneven similarities
        f = rand(gen, 2, 300, 4) @ rand(gen, 4, 32) + 0.05 * f + 2.0 * rand(gen, 32)
        f[:, 250:] = f[:, :50]  # and 50 exact duplicates
    rel = torch.rand(2, 300, generator=gen, dtype=torch.float64)
    got = _dpp_greedy(normalize(f), rel, 300, method=method)
    for b in range(2):
        assert got[b].tolist() == ref_dpp(f[b].numpy(), rel[b].numpy(), 300)


def test_path_choice_by_cost():
    from pruners.cdpruner import _kernel_is_cheaper

    assert _kernel_is_cheaper(1, 729, 1152, 218) and _kernel_is_cheaper(8, 729, 3584, 218)
    assert not _kernel_is_cheaper(1, 729, 1152, 72)  # few picks: one matrix-vector product each
    assert not _kernel_is_cheaper(1, 729, 64, 218)  # small D: the factors are cheaper
    assert not _kernel_is_cheaper(1, 20_000, 1152, 2_000)  # the kernel would not fit


def test_ties_go_to_lowest_index():
    f = torch.eye(10, dtype=torch.float64)  # S = I: the gains are r^2 throughout
    assert cdpruner_dpp_select(f, torch.ones(10, dtype=torch.float64), 10).tolist() == list(range(10))
    rel = torch.tensor([0.5, 1.0, 0.5, 1.0, 0.2, 0.5, 1.0, 0.0, 0.2, 0.5], dtype=torch.float64)
    want = [1, 3, 6, 0, 2, 5, 9, 4, 8, 7]  # descending r, ties lowest; r = 0 has no gain: last
    assert cdpruner_dpp_select(f, rel, 10).tolist() == ref_dpp(f.numpy(), rel.numpy(), 10) == want
    img, txt = torch.eye(10, dtype=torch.float64), torch.eye(10, dtype=torch.float64)[:1]
    # token 0 has cosine 1 with the text: the least relevant; the rest have cosine 0 and tie
    assert cdpruner_select(f, img, txt, 10).tolist() == list(range(1, 10)) + [0]


def test_full_duplicates_pick_the_lowest_copy_then_fall_back(gen):
    base_f, base_img = rand(gen, 6, 8), rand(gen, 6, 4)
    f, img = torch.cat([base_f, base_f]), torch.cat([base_img, base_img])  # token i + 6 duplicates token i
    txt = rand(gen, 2, 4)
    got = cdpruner_select(f, img, txt, 12).tolist()
    assert got == ref_cdpruner(*np64(f, img, txt), 12)
    rel = cdpruner_relevance(img, txt)
    assert sorted(got[:6]) == list(range(6))  # the lower copy wins each tie; a copy has no gain after
    assert got[6:] == [6 + i for i in torch.sort(rel[:6], descending=True, stable=True).indices.tolist()]


def test_duplicated_features_with_distinct_relevance(gen):
    base = rand(gen, 5, 16)
    f = torch.cat([base, base[:3], rand(gen, 4, 16)])  # N = 12, tokens 5..7 repeat 0..2
    rel = torch.rand(12, generator=gen, dtype=torch.float64)
    for k in (1, 5, 9, 12):
        got = cdpruner_dpp_select(f, rel, k).tolist()
        assert got == ref_dpp(f.numpy(), rel.numpy(), k) and len(set(got)) == k
    got = cdpruner_dpp_select(f, rel, 9).tolist()
    assert all((i in got[:9]) != (i + 5 in got[:9]) for i in range(3))  # rank 9: one copy of each


def test_zero_vectors_come_last_without_nan(gen):
    f = rand(gen, 10, 6)
    f[[2, 7]] = 0.0
    img, txt = rand(gen, 10, 4), rand(gen, 1, 4)
    img[4] = 0.0
    got = cdpruner_select(f, img, txt, 10).tolist()
    assert got == ref_cdpruner(*np64(f, img, txt), 10)
    assert got[-2:] == [2, 7]  # L_jj = 0: no gain, and last in the fallback order
    assert cdpruner_dpp_select(torch.zeros(4, 3, dtype=torch.float64), torch.ones(4), 4).tolist() == [0, 1, 2, 3]


def test_rank_deficient_kernel_falls_back_to_descending_relevance(gen):
    f = rand(gen, 40, 5) @ rand(gen, 5, 24)  # rank 5
    rel = torch.rand(40, generator=gen, dtype=torch.float64)
    got = cdpruner_dpp_select(f, rel, 30).tolist()
    assert got == ref_dpp(f.numpy(), rel.numpy(), 30)
    rest = [i for i in torch.sort(rel, descending=True, stable=True).indices.tolist() if i not in got[:5]]
    assert got[5:] == rest[:25]
    assert got[0] == int(rel.argmax())


@pytest.mark.parametrize("n, d", [(30, 64), (30, 8)])
def test_k_equals_n_and_k_one(gen, n, d):
    f, img, txt = rand(gen, n, d), rand(gen, n, 16), rand(gen, 2, 16)
    got = cdpruner_select(f, img, txt, n).tolist()
    assert got == ref_cdpruner(*np64(f, img, txt), n) and sorted(got) == list(range(n))
    rel = cdpruner_relevance(img, txt)
    assert cdpruner_select(f, img, txt, 1).tolist() == [int(rel.argmax())]


def test_single_token():
    one = torch.ones(1, 3, dtype=torch.float64)
    assert cdpruner_select(one, one, one, 1).tolist() == [0]


def test_batched_leading_dims_equal_per_sample(gen):
    f, img, txt = rand(gen, 2, 3, 40, 48), rand(gen, 2, 3, 40, 6), rand(gen, 2, 3, 2, 6)
    f[1, 2, 30:] = f[1, 2, :10]  # this sample's rank is 30 < k; the others' is 40
    img[1, 2, 30:] = img[1, 2, :10]
    got = cdpruner_select(f, img, txt, 35)
    assert got.shape == (2, 3, 35)
    for i in range(2):
        for j in range(3):
            assert got[i, j].tolist() == ref_cdpruner(*np64(f[i, j], img[i, j], txt[i, j]), 35)
            assert got[i, j].tolist() == cdpruner_select(f[i, j], img[i, j], txt[i, j], 35).tolist()


def test_dpp_select_is_the_relevance_path_and_scale_free(gen):
    f, img, txt = rand(gen, 2, 60, 16), rand(gen, 2, 60, 8), rand(gen, 2, 1, 8)
    rel = cdpruner_relevance(img, txt)
    want = cdpruner_select(f, img, txt, 20)
    assert torch.equal(cdpruner_dpp_select(f, rel, 20), want)
    assert torch.equal(cdpruner_dpp_select(f, 1e3 * rel, 20), want)


def test_low_precision_inputs_compute_in_float32(gen):
    f, img, txt = rand(gen, 64, 32, dtype=torch.float32), rand(gen, 64, 8, dtype=torch.float32), rand(gen, 2, 8)
    got = cdpruner_select(f.bfloat16(), img.half(), txt.float(), 16)
    assert got.tolist() == cdpruner_select(f.bfloat16().float(), img.half().float(), txt.float(), 16).tolist()
    assert got.tolist() == ref_cdpruner(*np64(f.bfloat16(), img.half(), txt.float()), 16)


def test_large_pool_returns_k_distinct_picks(gen):
    n, k = 20_000, 2_000
    f, img, txt = rand(gen, n, 64), rand(gen, n, 64), rand(gen, 2, 64)
    got = cdpruner_select(f.float(), img.float(), txt.float(), k)
    assert got.shape == (k,) and len(set(got.tolist())) == k
    assert int(got[0]) == int(cdpruner_relevance(img.float(), txt.float()).argmax())
    got = cdpruner_select(f, img, txt, k)  # float64: no two relevances within the tie tolerance
    rel = cdpruner_relevance(img, txt)
    greedy = set(got[:64].tolist())  # rank 64, then the rest by descending relevance
    rest = [i for i in torch.sort(rel, descending=True).indices.tolist() if i not in greedy]
    assert got[64:].tolist() == rest[: k - 64]


@pytest.mark.gpu
def test_cuda_matches_cpu(gen):
    f, img, txt = rand(gen, 2, 729, 256), rand(gen, 2, 729, 64), rand(gen, 2, 2, 64)
    want = cdpruner_select(f, img, txt, 218)
    assert torch.equal(cdpruner_select(f.cuda(), img.cuda(), txt.cuda(), 218).cpu(), want)
    rel = cdpruner_relevance(img, txt)
    for method in ("kernel", "factor"):
        assert torch.equal(_dpp_greedy(normalize(f).cuda(), rel.cuda(), 218, method=method).cpu(), want)


# ---- bad input ----


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"features": [[1.0]]}, "features"),
        ({"features": torch.ones(5, 4, dtype=torch.long)}, "features"),
        ({"features": torch.ones(4)}, "features"),
        ({"features": torch.full((5, 4), float("nan"))}, "features"),
        ({"image_embeds": torch.ones(6, 3)}, "image_embeds"),
        ({"image_embeds": torch.ones(3)}, "image_embeds"),
        ({"image_embeds": torch.full((5, 3), float("inf"))}, "image_embeds"),
        ({"text_embeds": torch.ones(2, 4)}, "text_embeds"),
        ({"text_embeds": torch.ones(3)}, "text_embeds"),
        ({"text_embeds": torch.ones(2, 2, 3)}, "text_embeds"),
        ({"text_embeds": torch.ones(0, 3)}, "text_embeds"),
        ({"k": 0}, "k"),
        ({"k": 6}, "k"),
        ({"k": 2.0}, "k"),
        ({"k": True}, "k"),
    ],
)
def test_select_rejects_bad_input(kwargs, match):
    args = {"features": torch.ones(5, 4), "image_embeds": torch.ones(5, 3), "text_embeds": torch.ones(2, 3), "k": 2}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        cdpruner_select(**args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"relevance": -torch.ones(5)}, r"relevance must be >= 0.*-1"),
        ({"relevance": torch.ones(4)}, "relevance"),
        ({"relevance": torch.full((5,), float("nan"))}, "relevance"),
        ({"features": torch.ones(5)}, "features"),
        ({"k": 9}, r"k must be in \[1, 5\]"),
    ],
)
def test_dpp_select_rejects_bad_input(kwargs, match):
    args = {"features": torch.ones(5, 4), "relevance": torch.ones(5), "k": 2}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        cdpruner_dpp_select(**args)


@pytest.mark.parametrize(
    "img, txt, match",
    [
        (torch.ones(5), torch.ones(2, 3), "image_embeds"),
        (torch.ones(5, 3), torch.ones(2, 4), "text_embeds"),
        (torch.ones(2, 5, 3), torch.ones(3, 2, 3), "text_embeds"),
        (torch.ones(5, 3, dtype=torch.int32), torch.ones(2, 3), "image_embeds"),
    ],
)
def test_relevance_rejects_bad_input(img, txt, match):
    with pytest.raises(ValueError, match=match):
        cdpruner_relevance(img, txt)

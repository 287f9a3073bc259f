"""DART selection against a float64 reference written from the contract (plain loops)."""

import numpy as np
import pytest
import references as ref
import torch

from pruners.dart import dart_select, dart_token_topk


def reference_dart(hidden, keys, image_start, image_len, token_topk, pivot_image=4, pivot_text=4, order="set"):
    """DART one pivot at a time; `order` = "set" (the contract), "ascending" or "insertion" (for contrast)."""
    h, k = np.asarray(hidden, np.float64), np.asarray(keys, np.float64)
    text_start = image_start + image_len
    norm = [sum(abs(float(x)) for x in row) for row in k]
    image_piv = sorted(range(image_start, text_start), key=lambda i: (-norm[i], i))[:pivot_image]
    text_piv = sorted(range(text_start, len(h)), key=lambda i: (-norm[i], i))[:pivot_text]
    pivots = {
        "set": list(set(image_piv + text_piv)),
        "ascending": sorted(image_piv + text_piv),
        "insertion": image_piv + text_piv,
    }[order]
    kept = {i - image_start for i in image_piv}
    pool = [i for i in range(image_len) if i not in kept]
    for p in pivots:
        sim = ref.cos_matrix(h[[p]], h[image_start:text_start])[0]
        pick = sorted(pool, key=lambda i: (sim[i], i))[:token_topk]
        kept.update(pick)
        pool = [i for i in pool if i not in pick]
    return sorted(kept)


def rand(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


def check(hidden, keys, image_start, image_len, token_topk, pivot_image=4, pivot_text=4):
    got = dart_select(hidden, keys, image_start, image_len, token_topk, pivot_image, pivot_text)
    assert got.dtype == torch.long and got.shape == (pivot_image + (pivot_image + pivot_text) * token_topk,)
    want = reference_dart(hidden, keys, image_start, image_len, token_topk, pivot_image, pivot_text)
    assert got.tolist() == want
    return got


@pytest.mark.parametrize(
    "image_start, image_len, text, token_topk, pivot_image, pivot_text",
    [
        (0, 50, 10, 5, 4, 4),
        (7, 64, 12, 3, 4, 4),
        (35, 100, 30, 11, 4, 4),
        (3, 40, 6, 2, 2, 6),
        (5, 30, 4, 7, 0, 4),
        (5, 30, 0, 6, 4, 0),
        (1, 9, 2, 4, 1, 1),
    ],
)
def test_matches_reference_random(gen, image_start, image_len, text, token_topk, pivot_image, pivot_text):
    length = image_start + image_len + text
    check(rand(gen, length, 24), rand(gen, length, 8), image_start, image_len, token_topk, pivot_image, pivot_text)


@pytest.mark.parametrize("image_start", [0, 35])
@pytest.mark.parametrize("keep, token_topk, kept", [(218, 27, 220), (146, 18, 148), (72, 9, 76)])
def test_streamvln_single_frame(gen, image_start, keep, token_topk, kept):
    length = image_start + 729 + 30
    assert dart_token_topk(keep) == token_topk
    got = check(rand(gen, length, 256), rand(gen, length, 128), image_start, 729, token_topk)
    assert len(got) == kept and int(got.max()) < 729


@pytest.mark.slow
@pytest.mark.parametrize("image_start", [0, 35])
def test_streamvln_nine_frames(gen, image_start):
    length = image_start + 9 * 729 + 30
    got = check(rand(gen, length, 256), rand(gen, length, 128), image_start, 9 * 729, dart_token_topk(9 * 218))
    assert dart_token_topk(9 * 218) == 245 and len(got) == 4 + 8 * 245


def test_processing_order_is_the_cpython_set_order():
    # image [s, s + 12): pivot a = 0 (largest key norm), candidates X = 1, Y = 2, Z = 3, text pivot t = s + 12.
    # a ranks X then Y least similar, t ranks X then Z: whichever pivot comes first takes X.
    e1, e2, e3 = torch.eye(3, dtype=torch.float64)
    image = torch.stack([e1, -(e1 + e2), -0.6 * e1 + 0.8 * e3, -0.6 * e2 + 0.8 * e3] + [e1 + e2 + e3] * 8)
    text = torch.stack([e2] * 3)
    for image_start, want in [(0, [0, 1, 3]), (20, [0, 1, 2])]:
        hidden = torch.cat([torch.ones(image_start, 3, dtype=torch.float64), image, text])
        keys = torch.ones(len(hidden), 2, dtype=torch.float64)
        keys[[image_start, image_start + 12]] = 10.0
        got = dart_select(hidden, keys, image_start, 12, 1, pivot_image=1, pivot_text=1)
        assert got.tolist() == want == reference_dart(hidden, keys, image_start, 12, 1, 1, 1)
    assert list({20, 32}) == [32, 20]  # at s = 20 the text pivot goes first: neither insertion nor ascending
    for order in ("ascending", "insertion"):
        assert reference_dart(hidden, keys, 20, 12, 1, 1, 1, order=order) == [0, 1, 3]


def test_set_order_changes_result_on_random_inputs():
    # 8 pivots live in a 32-slot set: below position 32 it iterates ascending, past 32 it wraps
    for seed in range(3):
        gen = torch.Generator().manual_seed(seed)
        hidden, keys = rand(gen, 70, 6), rand(gen, 70, 4)
        low = check(hidden[:30], keys[:30], 0, 20, 2)
        assert low.tolist() == reference_dart(hidden[:30], keys[:30], 0, 20, 2, order="ascending")
        high = check(hidden, keys, 20, 40, 4)
        assert high.tolist() != reference_dart(hidden, keys, 20, 40, 4, order="ascending")


def test_key_norm_ties_go_to_lowest_position(gen):
    hidden = rand(gen, 60, 16)
    keys = torch.ones(60, 4, dtype=torch.float64)  # every L1 norm ties
    got = check(hidden, keys, 10, 40, 3)
    assert set(range(4)) <= set(got.tolist())  # image pivots = the first four image positions
    keys = torch.randint(-1, 2, (60, 4), generator=gen).to(torch.float64)  # many integer ties
    check(hidden, keys, 10, 40, 3)


def test_cosine_ties_exact_pm1_vectors(gen):
    # +-1 rows of 16 dims: normalised entries +-1/4, cosines are exact multiples of 1/16
    for image_start in (0, 13):
        length = image_start + 200 + 20
        hidden = torch.randint(0, 2, (length, 16), generator=gen).to(torch.float64) * 2 - 1
        keys = torch.randint(-1, 2, (length, 3), generator=gen).to(torch.float64)
        for token_topk in (1, 9, 24):
            check(hidden, keys, image_start, 200, token_topk)


def test_identical_tokens_keep_the_lowest_positions():
    hidden = torch.ones(50, 8, dtype=torch.float64)  # every cosine is 1
    keys = torch.ones(50, 4, dtype=torch.float64)
    got = check(hidden, keys, 5, 40, 3)
    assert got.tolist() == list(range(4 + 8 * 3))


def test_duplicated_tokens(gen):
    hidden, keys = rand(gen, 90, 16), rand(gen, 90, 8)
    hidden[10:40] = hidden[9]  # a block of exact duplicates
    hidden[50:60] = -hidden[9]
    keys[10:40] = keys[9]
    check(hidden, keys, 2, 80, 6)


def test_zero_vectors(gen):
    hidden, keys = rand(gen, 70, 16), rand(gen, 70, 8)
    hidden[[3, 10, 11, 12, 40]] = 0.0  # cosine 0 with everything
    keys[:20] = 0.0
    check(hidden, keys, 1, 60, 5)
    hidden[:] = 0.0  # every pivot sees all-zero cosines: lowest positions win
    keys[:] = 1.0
    assert check(hidden, keys, 1, 60, 5).tolist() == list(range(44))


def test_token_topk_extremes(gen):
    hidden, keys = rand(gen, 50, 12), rand(gen, 50, 6)
    one = check(hidden, keys, 4, 36, 1)
    assert len(one) == 12
    only_pivots = check(hidden, keys, 4, 36, 0)
    assert len(only_pivots) == 4 and set(only_pivots.tolist()) <= set(one.tolist())
    # pool exactly exhausted: 36 - 4 = 32 = 8 * 4, every image position is kept
    assert check(hidden, keys, 4, 36, 4).tolist() == list(range(36))
    with pytest.raises(ValueError, match=r"token_topk = 5 .* pool has image_len - pivot_image = 32.*\[0, 4\]"):
        dart_select(hidden, keys, 4, 36, 5)


def test_no_text_positions_with_pivot_text_zero(gen):
    hidden, keys = rand(gen, 30, 8), rand(gen, 30, 4)
    check(hidden, keys, 2, 28, 6, pivot_text=0)
    with pytest.raises(
        ValueError, match=r"pivot_text must be in \[0, 0\] \(the text positions after the image\), got 4"
    ):
        dart_select(hidden, keys, 2, 28, 3)


def test_dtypes(gen):
    hidden, keys = rand(gen, 120, 32), rand(gen, 120, 16)
    want = dart_select(hidden.float(), keys.float(), 10, 100, 9)
    assert want.tolist() == reference_dart(hidden.float(), keys.float(), 10, 100, 9)
    bf_h, bf_k = hidden.bfloat16(), keys.bfloat16()
    assert torch.equal(dart_select(bf_h, bf_k, 10, 100, 9), dart_select(bf_h.float(), bf_k.float(), 10, 100, 9))
    assert torch.equal(
        dart_select(hidden.half(), keys.half(), 10, 100, 9),
        dart_select(hidden.half().float(), keys.half().float(), 10, 100, 9),
    )


@pytest.mark.parametrize(
    "keep, pivot_image, pivot_text, want",
    [(218, 4, 4, 27), (146, 4, 4, 18), (72, 4, 4, 9), (128, 4, 4, 16), (5, 4, 4, 0), (72, 2, 6, 9), (72, 0, 3, 24)],
)
def test_dart_token_topk(keep, pivot_image, pivot_text, want):
    assert dart_token_topk(keep, pivot_image, pivot_text) == want


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"keep": 0}, r"keep must be >= 1, got 0"),
        ({"keep": 72.0}, r"keep must be an int >= 1, got 72.0"),
        ({"keep": True}, r"keep must be an int >= 1, got True"),
        ({"keep": 72, "pivot_image": -1}, r"pivot_image must be >= 0, got -1"),
        ({"keep": 72, "pivot_text": "4"}, r"pivot_text must be an int >= 0, got '4'"),
        ({"keep": 72, "pivot_image": 0, "pivot_text": 0}, r"pivot_image \+ pivot_text must be >= 1, got 0 \+ 0"),
    ],
)
def test_dart_token_topk_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        dart_token_topk(**kwargs)


H, K = torch.zeros(40, 8, dtype=torch.float64), torch.zeros(40, 4, dtype=torch.float64)
GOOD = {"hidden": H, "keys": K, "image_start": 2, "image_len": 30, "token_topk": 2}


@pytest.mark.parametrize(
    "change, match",
    [
        ({"hidden": H.numpy()}, r"hidden must be a torch.Tensor"),
        ({"hidden": H.long()}, r"hidden must be a floating tensor"),
        ({"hidden": H[None]}, r"hidden \(L, D\) and keys \(L, Dk\) must be 2-D .* \(1, 40, 8\)"),
        ({"hidden": H[:, 0]}, r"hidden must have shape \(L, D\)"),
        ({"hidden": H.clone().fill_(float("nan"))}, r"hidden contains NaN"),
        (
            {"keys": K[:39]},
            r"hidden \(L, D\) and keys \(L, Dk\) must be 2-D with the same L, got \(40, 8\) and \(39, 4\)",
        ),
        ({"keys": K[0]}, r"keys must have shape \(L, Dk\)"),
        ({"keys": K.clone().fill_(float("inf"))}, r"keys contains NaN or inf"),
        ({"image_start": -1}, r"image_start must be in \[0, 39\], got -1"),
        ({"image_start": 40}, r"image_start must be in \[0, 39\], got 40"),
        ({"image_start": 2.0}, r"image_start must be an int in \[0, 39\], got 2.0"),
        ({"image_len": 0}, r"image_len must be in \[1, 38\], got 0"),
        ({"image_len": 39}, r"image_len must be in \[1, 38\], got 39"),
        ({"token_topk": -1}, r"token_topk must be >= 0, got -1"),
        ({"token_topk": None}, r"token_topk must be an int >= 0, got None"),
        ({"token_topk": 4}, r"token_topk = 4 needs .* = 32 candidates but the pool has image_len - pivot_image = 26"),
        ({"pivot_image": 31}, r"pivot_image must be in \[0, 30\] \(image_len\), got 31"),
        ({"pivot_text": 9}, r"pivot_text must be in \[0, 8\] \(the text positions after the image\), got 9"),
        ({"pivot_image": 1.5}, r"pivot_image must be an int >= 0, got 1.5"),
        ({"pivot_image": 0, "pivot_text": 0}, r"pivot_image \+ pivot_text must be >= 1"),
    ],
)
def test_dart_select_bad_input(change, match):
    with pytest.raises(ValueError, match=match):
        dart_select(**{**GOOD, **change})

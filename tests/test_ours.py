"""A-MMR, base importance and query-guided importance against float64 references."""

import numpy as np
import pytest
import references as ref
import torch

from pruners.ours import a_mmr_select, base_importance, query_guided_importance


def rand(gen, *shape, dtype=torch.float64):
    return torch.randn(*shape, generator=gen, dtype=dtype)


def test_base_importance_matches_reference(gen):
    f, g = rand(gen, 729, 1152), rand(gen, 1152)
    got = base_importance(f, g)
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), ref.base_importance(f.numpy(), g.numpy()), rtol=0, atol=1e-12)
    assert float(got.min()) == 0.0 and 0.999 < float(got.max()) < 1.0


def test_base_importance_constant_similarity_is_zero_not_nan():
    f = torch.ones(5, 4, dtype=torch.float64)
    assert torch.equal(base_importance(f, torch.ones(4, dtype=torch.float64)), torch.zeros(5, dtype=torch.float64))


@pytest.mark.parametrize("k", [218, 146, 72])
def test_a_mmr_matches_reference_real_shapes(gen, k):
    f = rand(gen, 729, 1152)
    imp = base_importance(f, f.mean(0))
    got = a_mmr_select(f, imp, k)
    assert got.dtype == torch.long and got.shape == (k,)
    assert got.tolist() == ref.a_mmr(f.numpy(), imp.numpy(), k)


def test_a_mmr_leading_dims_equal_per_sample(gen):
    f = rand(gen, 2, 3, 50, 16)
    imp = torch.rand(2, 3, 50, generator=gen, dtype=torch.float64)
    got = a_mmr_select(f, imp, 12)
    assert got.shape == (2, 3, 12)
    for i in range(2):
        for j in range(3):
            assert got[i, j].tolist() == ref.a_mmr(f[i, j].numpy(), imp[i, j].numpy(), 12)


@pytest.mark.parametrize("method", ["gram", "incremental", "lazy"])
@pytest.mark.parametrize("structured", [False, True])
def test_greedy_methods_pick_identically(gen, method, structured):
    from pruners._common import normalize
    from pruners._greedy import greedy_mmr

    f = rand(gen, 2, 300, 32)
    if structured:  # low-rank features with a shared offset: high, uneven similarities
        f = rand(gen, 2, 300, 3) @ rand(gen, 3, 32) + 0.1 * f + 2.0 * rand(gen, 32)
    f = normalize(f)
    w = torch.rand(2, 300, generator=gen, dtype=torch.float64)
    got = greedy_mmr(f, w, w.argmax(-1), 120, method=method)
    for b in range(2):
        assert got[b].tolist() == ref.a_mmr(f[b].numpy(), w[b].numpy(), 120)


def test_lazy_is_used_for_pooled_history_and_matches_reference(gen):
    f = rand(gen, 8 * 300, 1100)  # M * D above the lazy threshold
    imp = base_importance(f, f.mean(0))
    assert a_mmr_select(f, imp, 300).tolist() == ref.a_mmr(f.numpy(), imp.numpy(), 300)


def test_lazy_rejects_negative_weights(gen):
    from pruners._greedy import greedy_mmr

    f = torch.eye(4, dtype=torch.float64)[None]
    with pytest.raises(ValueError, match="non-negative"):
        greedy_mmr(f, -torch.ones(1, 4, dtype=torch.float64), torch.zeros(1, dtype=torch.long), 2, method="lazy")


def test_a_mmr_ties_go_to_lowest_index():
    # one-hot features: all cosines are exactly 0 or 1; equal importance everywhere -> 0, 1, 2, ...
    f = torch.eye(10, dtype=torch.float64)
    assert a_mmr_select(f, torch.ones(10, dtype=torch.float64), 10).tolist() == list(range(10))
    imp = torch.tensor([0.5, 1.0, 0.5, 1.0, 0.2, 0.5, 1.0, 0.0, 0.2, 0.5], dtype=torch.float64)
    assert a_mmr_select(f, imp, 10).tolist() == ref.a_mmr(f.numpy(), imp.numpy(), 10) == [1, 3, 6, 0, 2, 5, 9, 4, 8, 7]


def test_a_mmr_duplicates_and_zero_vectors_never_repeat(gen):
    base = rand(gen, 4, 8)
    f = torch.cat([base, base, base[:2], torch.zeros(2, 8, dtype=torch.float64)])  # N = 12
    imp = torch.rand(12, generator=gen, dtype=torch.float64)
    got = a_mmr_select(f, imp, 12)
    assert sorted(got.tolist()) == list(range(12))
    assert got.tolist() == ref.a_mmr(f.numpy(), imp.numpy(), 12)
    assert torch.isfinite(base_importance(f, f.mean(0))).all()


def test_a_mmr_duplicate_is_redundant(gen):
    base = rand(gen, 6, 8)
    f = torch.cat([base, base[:1]])  # token 6 duplicates token 0
    imp = torch.tensor([1.0, 0.1, 0.1, 0.1, 0.1, 0.1, 1.0], dtype=torch.float64)
    got = a_mmr_select(f, imp, 6).tolist()
    assert got[0] == 0 and 6 not in got  # its distinctness is 0 once token 0 is picked


@pytest.mark.parametrize("k", [1, 10])
def test_a_mmr_k_edges(gen, k):
    f = rand(gen, 10, 5)
    imp = torch.rand(10, generator=gen, dtype=torch.float64)
    got = a_mmr_select(f, imp, k)
    assert got.tolist() == ref.a_mmr(f.numpy(), imp.numpy(), k)
    assert got[0] == imp.argmax()


def test_a_mmr_half_precision_computes_in_float32(gen):
    f = rand(gen, 64, 32, dtype=torch.float32)
    imp = torch.rand(64, generator=gen)
    assert a_mmr_select(f.half(), imp.half(), 16).tolist() == ref.a_mmr(
        f.half().double().numpy(), imp.half().double().numpy(), 16
    )
    assert base_importance(f.bfloat16(), f.mean(0).bfloat16()).dtype == torch.float32


def test_query_guided_matches_reference(gen):
    f, q = rand(gen, 8 * 72, 64), rand(gen, 72, 64)
    imp = torch.rand(8 * 72, generator=gen, dtype=torch.float64)
    got = query_guided_importance(f, imp, q, alpha=0.3)
    np.testing.assert_allclose(got.numpy(), ref.query_guided(f.numpy(), imp.numpy(), q.numpy(), 0.3), atol=1e-12)
    assert torch.equal(query_guided_importance(f, imp, q, alpha=1.0), imp)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda f, i: a_mmr_select(f, i, 0), r"k must be in \[1, 10\]"),
        (lambda f, i: a_mmr_select(f, i, 11), r"k must be in \[1, 10\]"),
        (lambda f, i: a_mmr_select(f, i, 2.0), "k must be an int"),
        (lambda f, i: a_mmr_select(f, i[:5], 3), "importance shape"),
        (lambda f, i: a_mmr_select(f[:, :0], i, 3), "features must not be empty"),
        (lambda f, i: a_mmr_select(f.long(), i, 3), "floating"),
        (lambda f, i: a_mmr_select(f * float("nan"), i, 3), "NaN or inf"),
        (lambda f, i: a_mmr_select(f, i * float("inf"), 3), "importance contains NaN or inf"),
        (lambda f, i: base_importance(f, f[0, :3]), "feature dim"),
        (lambda f, i: base_importance(f, f[:2]), "leading dims"),
        (lambda f, i: query_guided_importance(f, i, f, alpha=1.5), r"alpha must be in \[0, 1\]"),
        (lambda f, i: query_guided_importance(f, i, f[:, :2]), "feature dim"),
    ],
)
def test_bad_input_raises_value_error(gen, call, match):
    f, i = rand(gen, 10, 4), torch.rand(10, generator=gen, dtype=torch.float64)
    with pytest.raises(ValueError, match=match):
        call(f, i)


def test_inputs_that_require_grad_are_fine(gen):
    f = rand(gen, 300, 16).requires_grad_()
    imp = base_importance(f, f.mean(0))
    assert a_mmr_select(f, imp, 40).tolist() == ref.a_mmr(f.detach().numpy(), imp.detach().numpy(), 40)


@pytest.mark.parametrize("burst", [1, 2, 4, 1000])
@pytest.mark.parametrize("structured", [False, True])
def test_single_sequence_lazy_loop_matches_reference_on_every_branch(gen, burst, structured):
    from pruners._common import normalize
    from pruners._greedy import _lazy_one

    f = rand(gen, 400, 24)
    if structured:  # clustered features with duplicates: long runs of stale leaders, bulk refreshes
        f = rand(gen, 400, 2) @ rand(gen, 2, 24) + 0.05 * f + 3.0 * rand(gen, 24)
        f[200:210] = f[5]
    f = normalize(f)
    w = torch.rand(400, generator=gen, dtype=torch.float64)
    got = _lazy_one(f, w, int(w.argmax()), 150, burst=burst)
    assert got.tolist() == ref.a_mmr(f.numpy(), w.numpy(), 150)

"""FasterVLM's [CLS]-attention top-k against a float64 reference written from the contract."""

import numpy as np
import pytest
import torch

from pruners.fastervlm import fastervlm_select


def ref_select(att, k):
    """att (H, N) numpy: top-k of the head mean (ties lowest index), ascending."""
    h, n = att.shape
    mean = []
    for i in range(n):
        total = 0.0
        for j in range(h):
            total += float(att[j, i])
        mean.append(total / h)
    order = sorted(range(n), key=lambda i: (-mean[i], i))
    return sorted(order[:k])


def softmax_rows(gen, h, n):
    return torch.randn(h, n, generator=gen, dtype=torch.float64).mul(3).softmax(dim=-1)


@pytest.mark.parametrize("k", [1, 72, 145, 218, 728, 729])
def test_matches_reference_streamvln_shape(gen, k):
    att = softmax_rows(gen, 16, 729)
    got = fastervlm_select(att, k)
    assert got.dtype == torch.long and got.shape == (k,)
    assert got.tolist() == ref_select(att.numpy(), k)


def test_batched_leading_dims(gen):
    att = torch.rand(2, 3, 16, 50, generator=gen, dtype=torch.float64)
    got = fastervlm_select(att, 7)
    assert got.shape == (2, 3, 7)
    for b in range(2):
        for c in range(3):
            assert got[b, c].tolist() == ref_select(att[b, c].numpy(), 7)


def test_ties_go_to_lowest_index(gen):
    att = torch.randint(0, 3, (4, 200), generator=gen).to(torch.float64)  # integer sums: exact ties
    for k in (1, 13, 100, 199, 200):
        assert fastervlm_select(att, k).tolist() == ref_select(att.numpy(), k)
    flat = torch.full((16, 729), 1 / 729, dtype=torch.float64)
    assert torch.equal(fastervlm_select(flat, 218), torch.arange(218))
    two = torch.zeros(3, 10, dtype=torch.float64)
    two[:, 7] = two[:, 2] = 1.0
    assert fastervlm_select(two, 1).tolist() == [2]
    assert fastervlm_select(two, 3).tolist() == [0, 2, 7]


def test_k_one_and_k_n(gen):
    att = softmax_rows(gen, 16, 729)
    assert fastervlm_select(att, 1).tolist() == [int(att.mean(dim=0).argmax())]
    assert torch.equal(fastervlm_select(att, 729), torch.arange(729))
    assert fastervlm_select(torch.tensor([[0.3]], dtype=torch.float64), 1).tolist() == [0]


def test_head_mean_not_single_head():
    att = torch.tensor([[0.9, 0.0, 0.1], [0.0, 0.5, 0.5], [0.0, 0.5, 0.4]], dtype=torch.float64)
    # head means 0.3, 0.333, 0.333: token 0 wins head 0 but loses on the mean; 1 and 2 tie -> 1
    assert fastervlm_select(att, 1).tolist() == [1]
    assert fastervlm_select(att, 2).tolist() == [1, 2]


def test_single_head_proxy_is_plain_topk(gen):
    scores = torch.rand(729, generator=gen, dtype=torch.float64)
    got = fastervlm_select(scores[None], 145)
    assert got.tolist() == sorted(np.argsort(-scores.numpy(), kind="stable")[:145].tolist())


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_low_precision_inputs(gen, dtype):
    att = (torch.randint(0, 8, (4, 64), generator=gen) / 8).to(dtype)  # exact in every dtype
    got = fastervlm_select(att, 20)
    assert got.dtype == torch.long
    assert got.tolist() == ref_select(att.double().numpy(), 20)


@pytest.mark.parametrize(
    "att, k, name",
    [
        ([[0.1, 0.2]], 1, "cls_attention"),
        (torch.ones(2, 5, dtype=torch.long), 1, "cls_attention"),
        (torch.ones(5), 1, "cls_attention"),
        (torch.ones(2, 0), 1, "cls_attention"),
        (torch.tensor([[0.1, float("nan")]]), 1, "cls_attention"),
        (torch.tensor([[0.1, float("inf")]]), 1, "cls_attention"),
        (torch.ones(2, 5), 0, "k"),
        (torch.ones(2, 5), 6, "k"),
        (torch.ones(2, 5), 2.0, "k"),
        (torch.ones(2, 5), True, "k"),
        (torch.ones(2, 5), None, "k"),
    ],
)
def test_bad_input_names_argument(att, k, name):
    with pytest.raises(ValueError, match=name):
        fastervlm_select(att, k)

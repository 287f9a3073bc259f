"""VisPruner (Zhang et al., ICCV 2025): important tokens by visual attention plus diverse tokens."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._common import (
    check_features_and_scores,
    check_fraction,
    check_k,
    check_tensor,
    compute_dtype,
    normalize,
    topk_lowest_index,
    unit_cosine,
)
from .base import FramePruner
from .registry import register_pruner

_MAX_DROP_PER_PASS = 8


_NEIGHBOURS = 32  # nearest neighbours kept per residual token (`_diverse`)
_CHUNK = 1024  # rows of the cosine matrix computed at a time


def _neighbours(normed: Tensor, tokens: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """For each of `tokens` `(B, R)`: its `m` most cosine-similar tokens among `tokens` (itself included), as token
    ids `(B, R, m)` and cosines `(B, R, m)`, most similar first; the cosine matrix is built `_CHUNK` rows at a time."""
    rows = torch.arange(normed.shape[0], device=normed.device)[:, None]
    feats = normed[rows, tokens]  # (B, R, D)
    m = min(m, tokens.shape[1])
    ids, vals = [], []
    for start in range(0, tokens.shape[1], _CHUNK):
        v, i = torch.topk(unit_cosine(feats[:, start : start + _CHUNK], feats), m, dim=-1)  # (B, c, m) descending
        ids.append(torch.gather(tokens[:, None, :].expand(-1, i.shape[1], -1), 2, i))
        vals.append(v)
    return torch.cat(ids, dim=1), torch.cat(vals, dim=1)


def _diverse(normed: Tensor, residual: Tensor, k_div: int) -> Tensor:
    """VisPruner's de-duplication passes (see `vispruner_select`) over `residual` `(B, R)` down to `k_div` tokens."""
    bsz, n = normed.shape[:2]
    rows = torch.arange(bsz, device=normed.device)[:, None]
    slot = torch.full((bsz, n), -1, dtype=torch.long, device=normed.device)  # token -> row of the neighbour lists
    refreshed = 0
    while residual.shape[1] > k_div:
        length = residual.shape[1]
        if length <= refreshed // 2 or not refreshed:  # the lists' tokens are mostly gone: rebuild them
            near, near_cos = _neighbours(normed, residual, _NEIGHBOURS)
            slot[rows, residual] = torch.arange(length, device=normed.device)
            refreshed = length
        a, b = residual[:, 0::2], residual[:, 1::2]
        drop = min(_MAX_DROP_PER_PASS, length - k_div, math.ceil(length / 2))
        in_b = torch.zeros((bsz, n), dtype=torch.bool, device=normed.device)
        in_b[rows, b] = True
        at = slot[rows, a]  # (B, |a|) each a-member's row of the neighbour lists
        cand = near[rows, at]  # (B, |a|, m) its neighbours, most similar first
        hit = in_b.gather(1, cand.flatten(1)).view(cand.shape)
        first = hit.to(torch.uint8).argmax(dim=-1)  # the most similar neighbour in b
        m = near.shape[-1]
        redundancy = near_cos.flatten(1).gather(1, at * m + first)  # (B, |a|)
        missed = ~hit.gather(2, first[..., None]).squeeze(-1)  # (B, |a|) no neighbour in b: the max over all of b
        for row in missed.any(dim=-1).nonzero().flatten().tolist():
            cols = missed[row].nonzero().flatten()
            redundancy[row, cols] = unit_cosine(normed[row, a[row, cols]], normed[row, b[row]]).amax(dim=-1)
        survivors = torch.gather(a, 1, topk_lowest_index(redundancy, a.shape[1])[:, drop:])
        residual = torch.cat([survivors, b], dim=1)
    return residual


def siglip_attention_scores(attn: Tensor) -> Tensor:
    """Mean attention each token receives: `attn (..., H, N, N)` (rows = queries) -> `(..., N)`.

    SigLIP has no CLS token, so, as in VisPruner's SigLIP tower, the score of token j is
    `mean_h mean_q attn[h, q, j]` (mean over queries first, then over heads).
    """
    check_tensor("attn", attn, 3, "(..., H, N, N)")
    if attn.shape[-1] != attn.shape[-2]:
        raise ValueError(f"attn must be square in its last two dims (..., H, N, N), got {tuple(attn.shape)}")
    return attn.to(compute_dtype(attn)).mean(dim=-2).mean(dim=-2)


def vispruner_select(features: Tensor, attention: Tensor, k: int, important_ratio: float = 0.5) -> Tensor:
    """VisPruner's selection: `k_imp = int(k * important_ratio)` important tokens, then diverse ones.

    Important: the `k_imp` highest-attention tokens, in descending attention. Diverse: the other
    tokens, in descending attention, are reduced by passes until `k - k_imp` remain: each pass
    splits the list by position into even members a and odd members b and drops the
    `min(8, len - k_div, len(a))` a-members with the highest `max_b cos(a, b)`; the surviving
    a-members (in descending max-cosine order) followed by b form the next list.
    features `(..., N, D)`, attention `(..., N)` -> `(..., k)` long: important ++ diverse.
    Ties go to the lowest index (attention) or the earliest list position (max-cosine).

    Differences from upstream `encode_images` (Theia-4869/VisPruner): upstream indexes a with
    `len // 2` columns and crashes when a pass sees an odd-length list (on SigLIP's 729 tokens that
    is every even `k_imp`), and crashes or returns k - 1 tokens when a pass would drop more than
    len(a); here a has `ceil(len / 2)` members and a pass drops at most all of them, so exactly k
    tokens come back for every N and k. Upstream sorts with unstable argsort (fp16 ties arbitrary).
    Work: each a-member's max cosine to b is read from its nearest neighbours among the residual tokens (the first
    one in b; all of b only where none is), refreshed as the residual halves, so a pass costs O(|a| m) instead of
    O(|a| |b|): the same maxima, so the same picks (N = 20,000 in seconds instead of hours).
    """
    check_features_and_scores(features, attention, "attention")
    n, d = features.shape[-2:]
    k = check_k(k, n)
    important_ratio = check_fraction("important_ratio", important_ratio)
    lead = features.shape[:-2]
    dt = compute_dtype(features, attention)
    normed = normalize(features.to(dt)).reshape(-1, n, d)
    order = topk_lowest_index(attention.to(dt).reshape(-1, n), n)  # (B, N) descending attention
    k_imp = int(k * important_ratio)
    k_div = k - k_imp
    residual = order[:, k_imp:]
    if k_div > 0 and residual.shape[1] > k_div:
        residual = _diverse(normed, residual, k_div)
    picks = torch.cat([order[:, :k_imp], residual[:, :k_div]], dim=1)
    return picks.reshape(*lead, k)


@register_pruner("vispruner")
class VisPrunerPruner(FramePruner):
    """VisPruner with the vision tower's attention (`TokenBatch.attention`, e.g. from
    `siglip_attention_scores`) as the importance signal."""

    requires = ("attention",)

    def __init__(self, important_ratio: float = 0.5, **kwargs):
        super().__init__(**kwargs)
        self.important_ratio = check_fraction("important_ratio", important_ratio)

    def signal(self, features: Tensor, global_token: Tensor, attention: Tensor | None) -> Tensor | None:
        return attention

    def choose(self, features: Tensor, signal: Tensor | None, k: int) -> Tensor:
        return vispruner_select(features, signal, k, self.important_ratio)

"""The greedy max-marginal-relevance loop shared by A-MMR (Eq. 2) and DivPrune.

`greedy_mmr` picks `first`, then repeatedly `argmax_{i not picked} w_i * (1 - max_{j picked} s_ij)`
with `s` the cosine similarity (snapped to 1 for duplicates, `_common.snap_`); `torch.argmax`
returns the first maximum, so ties go to the lowest index, and a picked token is masked to -inf so
it is never picked again.

Three evaluation orders compute the same argmax at every step:
- "incremental": one (M, D) matrix-vector product per pick updates every running max similarity;
- "gram": rows of a precomputed (M, M) similarity matrix (DivPrune builds it anyway);
- "lazy": with `w >= 0` a candidate's score can only fall as picks accumulate, so a stale score is
  an upper bound. Each step refreshes the leader of the stale bounds; only candidates whose bound
  reaches its exact score can win, and only those are brought up to date, against all picks they
  have not seen, in one matrix product. A pair (candidate, pick) is computed at most once. For a
  single sequence (batch 1, the agent's case) the classic loop runs instead: refresh the best stale
  bound until the best bound is exact, with a bulk refresh after a burst of stale leaders; it skips
  the per-step passes over all M candidates.
In float64 the orders pick identical indices (tested); in float32 a candidate whose score ties
another's to rounding may go either way, since matrix products round differently by shape.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ._common import snap_, unit_cosine

_LAZY_MIN_ELEMENTS = 2**21  # M * D below this: a matvec is cheaper than lazy evaluation's per-step ops
_GRAM_MIN_FRACTION = 0.09  # a Gram matrix pays off from k ~ M / 11 (CPU, M = 729, B = 8)
_GRAM_MAX_BYTES = 512 * 2**20


def _distinct(max_sim: Tensor) -> Tensor:
    """`1 - max_sim`, with a max similarity snapped to 1 (`snap_`) giving exactly 0."""
    return F.threshold(1.0 - max_sim, 64 * torch.finfo(max_sim.dtype).eps, 0.0)


def _incremental_or_gram(normed: Tensor, weight: Tensor, first: Tensor, k: int, gram: Tensor | None) -> Tensor:
    b, m, _ = normed.shape
    rows = torch.arange(b, device=normed.device)

    def sims(p: Tensor) -> Tensor:  # (B,) -> (B, M), snapped at use by _distinct
        if gram is not None:
            return gram[rows, p]
        return torch.bmm(normed, normed[rows, p].unsqueeze(-1)).squeeze(-1)

    picks = [first]
    taken = torch.zeros(b, m, dtype=torch.bool, device=normed.device)
    taken[rows, first] = True
    max_sim = sims(first)
    score = torch.empty_like(weight)
    for t in range(1, k):
        torch.mul(weight, _distinct(max_sim), out=score)
        score.masked_fill_(taken, float("-inf"))
        p = score.argmax(dim=-1)
        picks.append(p)
        taken.scatter_(1, p.unsqueeze(1), True)
        if t + 1 < k:
            torch.maximum(max_sim, sims(p), out=max_sim)
    return torch.stack(picks, dim=1)


def _rows(x: Tensor, idx: Tensor) -> Tensor:
    """`x[b, idx[b]]` for contiguous x `(B, M, D)`, idx `(B, n)` -> `(B, n, D)`, by whole-row copies."""
    b, m, d = x.shape
    flat = (idx + torch.arange(b, device=x.device)[:, None] * m).reshape(-1)
    return x.view(b * m, d).index_select(0, flat).view(b, idx.shape[1], d)


def _lazy(normed: Tensor, weight: Tensor, first: Tensor, k: int) -> Tensor:
    b, m, d = normed.shape
    dev = normed.device
    normed = normed.contiguous()
    rows = torch.arange(b, device=dev)
    picks = torch.empty(b, k, dtype=torch.long, device=dev)
    picks[:, 0] = first
    picked = torch.empty(b, k, d, dtype=normed.dtype, device=dev)  # unit vectors of the picks
    picked[:, 0] = normed[rows, first]
    taken = torch.zeros(b, m, dtype=torch.bool, device=dev)
    taken[rows, first] = True
    max_sim = unit_cosine(normed, picked[:, :1]).squeeze(-1)  # (B, M), covers 1 pick
    seen = torch.ones(b, m, dtype=torch.long, device=dev)  # how many picks max_sim covers
    neg_inf = float("-inf")
    bound = (weight * (1.0 - max_sim)).masked_fill_(taken, neg_inf)  # exact where seen == t, else an upper bound
    for t in range(1, k):
        j = bound.argmax(dim=-1)  # refresh the leader: its bound becomes its exact score
        lo = int(seen[rows, j].min())
        if lo < t:
            s = unit_cosine(picked[:, lo:t], normed[rows, j].unsqueeze(1)).squeeze(-1).amax(dim=-1)
            sim = torch.maximum(max_sim[rows, j], s)
            max_sim[rows, j], seen[rows, j] = sim, t
            bound[rows, j] = weight[rows, j] * (1.0 - sim)
        lead = bound[rows, j]
        stale = (bound >= lead[:, None]) & (seen < t)  # only bounds reaching the leader's score can win
        n_stale = int(stale.sum(dim=-1).max())
        if 2 * n_stale > m:  # most are stale: bring everyone up to date in one product
            lo = int(seen.min())
            s = unit_cosine(normed, picked[:, lo:t]).amax(dim=-1)
            torch.maximum(max_sim, s, out=max_sim)
            seen.fill_(t)
            bound = (weight * (1.0 - max_sim)).masked_fill_(taken, neg_inf)
        elif n_stale:
            idx = torch.topk(stale.to(weight.dtype), n_stale, dim=-1).indices  # (B, n), stale first
            lo = int(seen.gather(1, idx).min())
            s = unit_cosine(_rows(normed, idx), picked[:, lo:t]).amax(dim=-1)  # (B, n)
            sim = torch.maximum(max_sim.gather(1, idx), s)
            max_sim.scatter_(1, idx, sim)
            seen.scatter_(1, idx, t)
            fresh = (weight.gather(1, idx) * (1.0 - sim)).masked_fill_(taken.gather(1, idx), neg_inf)
            bound.scatter_(1, idx, fresh)
        p = bound.argmax(dim=-1)  # every bound >= the leader's is exact now; the rest are below it
        picks[:, t] = p
        taken[rows, p] = True
        bound[rows, p] = neg_inf
        picked[:, t] = normed[rows, p]
    return picks


def _lazy_one(x: Tensor, w: Tensor, first: int, k: int, burst: int = 4) -> Tensor:
    """Lazy evaluation for one sequence, x `(M, D)`, w `(M,)`: the classic loop (refresh the best
    stale bound until the best is exact), which needs no pass over all M per refresh. After `burst`
    refreshes within one pick every bound reaching the refreshed one's score is brought up to date
    in one product, as in `_lazy`."""
    m, d = x.shape
    picks = torch.empty(k, dtype=torch.long, device=x.device)
    picks[0] = first
    picked = torch.empty(k, d, dtype=x.dtype, device=x.device)
    picked[0] = x[first]
    max_sim = snap_(x @ picked[0])  # (M,), covers 1 pick
    seen = torch.ones(m, dtype=torch.long, device=x.device)
    bound = w * (1.0 - max_sim)
    bound[first] = float("-inf")
    for t in range(1, k):
        tries = 0
        while True:
            j = int(bound.argmax())
            lo = int(seen[j])
            if lo == t:  # exact and no bound above it: the greedy pick
                break
            sim = torch.maximum(max_sim[j], snap_(picked[lo:t] @ x[j]).max())
            max_sim[j], seen[j] = sim, t
            bound[j] = w[j] * (1.0 - sim)
            tries += 1
            if tries == burst:
                stale = ((bound >= bound[j]) & (seen < t)).nonzero().squeeze(-1)
                if 2 * stale.numel() > m:  # most are stale: everyone in one product, no row copies
                    lo = int(seen.min())
                    torch.maximum(max_sim, snap_(x @ picked[lo:t].T).amax(dim=-1), out=max_sim)
                    seen.fill_(t)
                    picked_mask = bound == float("-inf")
                    bound = (w * (1.0 - max_sim)).masked_fill_(picked_mask, float("-inf"))
                elif stale.numel():
                    lo = int(seen[stale].min())
                    sim = torch.maximum(max_sim[stale], snap_(x.index_select(0, stale) @ picked[lo:t].T).amax(dim=-1))
                    max_sim[stale], seen[stale] = sim, t
                    bound[stale] = w[stale] * (1.0 - sim)
        picks[t] = j
        picked[t] = x[j]
        bound[j] = float("-inf")
    return picks


@torch.no_grad()
def greedy_mmr(
    normed: Tensor, weight: Tensor, first: Tensor, k: int, method: str = "auto", gram: Tensor | None = None
) -> Tensor:
    """Greedy MMR picks. normed `(B, M, D)` unit rows (zero rows allowed), weight `(B, M)`,
    first `(B,)` long, optional gram `(B, M, M)` similarities -> `(B, k)` long, in pick order
    (indices only, so it runs without autograd).
    `method`: "auto" (gram if given, else lazy for M >= 2048 with `w >= 0`, else incremental),
    "incremental", "lazy" or "gram"."""
    if method not in ("auto", "incremental", "lazy", "gram"):
        raise ValueError(f"method must be one of auto, incremental, lazy, gram; got {method!r}")
    if k == 1:
        return first.unsqueeze(-1).clone()
    b, m, d = normed.shape
    lazy_ok = bool((weight >= 0).all())
    if method == "lazy" and not lazy_ok:
        raise ValueError("lazy evaluation needs non-negative weights (scores must fall as picks accumulate)")
    if method == "auto" and gram is None:
        if lazy_ok and m * d >= _LAZY_MIN_ELEMENTS:
            method = "lazy"
        elif k >= _GRAM_MIN_FRACTION * m and b * m * m * normed.element_size() <= _GRAM_MAX_BYTES:
            method = "gram"
    if method == "lazy":
        if b == 1:
            return _lazy_one(normed[0], weight[0], int(first[0]), k).unsqueeze(0)
        return _lazy(normed, weight, first, k)
    if method == "gram" and gram is None:
        gram = unit_cosine(normed, normed)
    return _incremental_or_gram(normed, weight, first, k, None if method == "incremental" else gram)

"""The paper's method: A-MMR for the current frame, query-guided A-MMR for the history frames.

Pure functions (Eqs. 1-4 of the paper, plus the attention-based importance variant) and the `ours`
pruner with its three ablations (`ours_diversity_only`, `ours_semantics_only`, `ours_merge`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._common import (
    check_features_and_scores,
    check_fraction,
    check_k,
    check_same_lead,
    check_tensor,
    compute_dtype,
    cosine,
    normalize,
    topk_lowest_index,
)
from ._greedy import greedy_mmr
from .base import FramePruner
from .registry import register_pruner

IMPORTANCES = ("global_cosine", "attention", "pooler")


def _check_eps(eps: object) -> float:
    if not (isinstance(eps, (int, float)) and eps >= 0):
        raise ValueError(f"eps must be a number >= 0, got {eps!r}")
    return float(eps)


def _min_max(a: Tensor, eps: float) -> Tensor:
    """`(a_i - min_j a_j) / (max_j a_j - min_j a_j + eps)` over the last dim (Eq. 1's normalisation)."""
    lo, hi = a.amin(dim=-1, keepdim=True), a.amax(dim=-1, keepdim=True)
    return (a - lo) / (hi - lo + eps)


def base_importance(features: Tensor, global_token: Tensor, eps: float = 1e-6) -> Tensor:
    """Min-max normalised global-token similarity, paper Eq. 1.

    `A_i = cos(g, f_i)`, `I_i = (A_i - min_j A_j) / (max_j A_j - min_j A_j + eps)`.
    features `(..., N, D)`, global_token `(..., D)` -> `(..., N)` in [0, 1). A zero vector has
    cosine 0 with everything. Computed in float32 (float64 for float64 inputs).
    """
    check_tensor("features", features, 2, "(..., N, D)")
    check_tensor("global_token", global_token, 1, "(..., D)")
    check_same_lead("features", features, "global_token", global_token, 2, 1)
    if features.shape[-1] != global_token.shape[-1]:
        raise ValueError(
            f"feature dim of features ({features.shape[-1]}) and global_token ({global_token.shape[-1]}) differ"
        )
    eps = _check_eps(eps)
    dt = compute_dtype(features, global_token)
    a = cosine(features.to(dt), global_token.to(dt).unsqueeze(-2)).squeeze(-1)  # (..., N)
    return _min_max(a, eps)


def attention_importance(attention: Tensor, eps: float = 1e-6) -> Tensor:
    """Min-max normalised received attention (the `importance="attention"` variant of Eq. 1).

    `A_i = attn_i`, the attention token i receives in the vision tower (VisPruner's signal, e.g.
    `pruners.vispruner.siglip_attention_scores`), and, as in Eq. 1,
    `I_i = (A_i - min_j A_j) / (max_j A_j - min_j A_j + eps)` over the tokens of one frame.
    attention `(..., N)` -> `(..., N)` in [0, 1). Computed in float32 (float64 for float64 inputs).
    """
    check_tensor("attention", attention, 1, "(..., N)")
    eps = _check_eps(eps)
    return _min_max(attention.to(compute_dtype(attention)), eps)


def a_mmr_select(features: Tensor, importance: Tensor, k: int) -> Tensor:
    """Adaptive Maximal Marginal Relevance, paper Eq. 2.

    Picks `argmax_i I_i` first, then repeatedly
    `argmax_{i not in S} I_i * (1 - max_{j in S} cos(f_i, f_j))` until `|S| = k`.
    features `(..., N, D)`, importance `(..., N)` -> `(..., k)` long indices in pick order. Ties go
    to the lowest index; a picked token (or its exact duplicate's index) is never picked twice.
    """
    check_features_and_scores(features, importance, "importance")
    n, d = features.shape[-2:]
    k = check_k(k, n)
    lead = features.shape[:-2]
    dt = compute_dtype(features, importance)
    normed = normalize(features.to(dt)).reshape(-1, n, d)
    weight = importance.to(dt).reshape(-1, n)
    picks = greedy_mmr(normed, weight, weight.argmax(dim=-1), k)
    return picks.reshape(*lead, k)


def query_guided_importance(features: Tensor, importance: Tensor, queries: Tensor, alpha: float = 0.5) -> Tensor:
    """Query-guided re-weighting of history importance, paper Eqs. 3-4.

    `R_i = max_q cos(f_i, q)` over the kept current-frame tokens, and
    `I_final_i = I_i * (alpha + (1 - alpha) * R_i)`.
    features `(..., M, D)`, importance `(..., M)`, queries `(..., Q, D)` -> `(..., M)`.
    """
    check_features_and_scores(features, importance, "importance")
    check_tensor("queries", queries, 2, "(..., Q, D)")
    check_same_lead("features", features, "queries", queries, 2, 2)
    if features.shape[-1] != queries.shape[-1]:
        raise ValueError(f"feature dim of features ({features.shape[-1]}) and queries ({queries.shape[-1]}) differ")
    alpha = check_fraction("alpha", alpha)
    dt = compute_dtype(features, importance, queries)
    rel = cosine(features.to(dt), queries.to(dt)).amax(dim=-1)  # (..., M)
    return importance.to(dt) * (alpha + (1.0 - alpha) * rel)


@register_pruner("ours")
class OursPruner(FramePruner):
    """A-MMR on the current frame; history importance re-weighted by the kept current tokens
    (Eqs. 3-4), then one A-MMR over all history tokens (`history_budget="pooled"`, default) or
    per frame. Each frame's importance uses that frame's own signal and min-max.

    `importance` picks the base importance I of Eq. 1 (the query re-weighting of Eqs. 3-4 and
    A-MMR, Eq. 2, apply unchanged on top of it):

    - `"global_cosine"` (default, the paper's Eq. 1): `I_i = minmax_i cos(g, f_i)` with g the
      frame's `TokenBatch.global_token` / `history_global` (default: the mean patch).
    - `"attention"`: `I_i = minmax_i attn_i`, the vision-tower attention token i receives
      (`TokenBatch.attention` / `history_attention`, VisPruner's signal); `requires` includes
      `"attention"`, so a batch without it raises.
    - `"pooler"`: Eq. 1 with g the vision tower's pooling-head output, which the backend passes as
      `TokenBatch.global_token` / `history_global`; `needs_pooler` is True, which a backend whose
      tower has no head refuses (StreamVLN and NaVILA both drop SigLIP's head).

    `minmax_i a_i = (a_i - min_j a_j) / (max_j a_j - min_j a_j + eps)` over one frame's tokens.

    Ablation switches (class attributes): `uniform_importance = True` (I = 1, no query
    re-weighting: diversity only), `diversity = False` (top-k of the importance, no redundancy
    term), `merge = True` (pruned tokens averaged into their most similar kept token).
    """

    uniform_importance = False
    diversity = True

    def __init__(self, alpha: float = 0.5, eps: float = 1e-6, importance: str = "global_cosine", **kwargs):
        super().__init__(**kwargs)
        self.alpha = check_fraction("alpha", alpha)
        self.eps = _check_eps(eps)
        if importance not in IMPORTANCES:
            raise ValueError(f"importance must be one of {', '.join(IMPORTANCES)}; got {importance!r}")
        if self.uniform_importance and importance != "global_cosine":
            raise ValueError(
                f"pruner {self.name!r} uses importance = 1 for every token; importance={importance!r} does not apply"
            )
        self.importance = importance
        if importance == "attention":
            self.requires = (*type(self).requires, "attention")
        self.needs_pooler = importance == "pooler"

    def signal(self, features: Tensor, global_token: Tensor, attention: Tensor | None) -> Tensor:
        if self.uniform_importance:
            return torch.ones(features.shape[:-1], dtype=compute_dtype(features), device=features.device)
        if self.importance == "attention":
            if attention is None:
                raise ValueError(f"pruner {self.name!r} with importance='attention' needs attention, got None")
            check_features_and_scores(features, attention, "attention")
            return attention_importance(attention, self.eps)
        return base_importance(features, global_token, self.eps)

    def history_signal(self, history: Tensor, signal: Tensor, current_kept: Tensor) -> Tensor:
        if self.uniform_importance:
            return signal
        b, t, n, d = history.shape
        out = query_guided_importance(history.reshape(b, t * n, d), signal.reshape(b, t * n), current_kept, self.alpha)
        return out.reshape(b, t, n)

    def choose(self, features: Tensor, signal: Tensor, k: int) -> Tensor:
        if self.diversity:
            return a_mmr_select(features, signal, k)
        return topk_lowest_index(signal, k)

    def __repr__(self) -> str:
        return f"{super().__repr__()[:-1]}, importance={self.importance!r})"


@register_pruner("ours_diversity_only")
class OursDiversityOnly(OursPruner):
    """Ablation: importance = 1 for every current and history token, no query re-weighting
    (A-MMR reduces to greedy max-min cosine diversity with first pick 0); the `importance`
    option does not apply (only its default is accepted)."""

    uniform_importance = True


@register_pruner("ours_semantics_only")
class OursSemanticsOnly(OursPruner):
    """Ablation: top-k of the (query-guided) importance, no diversity term; ties to the lowest index."""

    diversity = False


@register_pruner("ours_merge")
class OursMerge(OursPruner):
    """Ablation: A-MMR selection, then every pruned token merged into its most similar kept token."""

    merge = True


@register_pruner("ours_attention")
class OursAttention(OursPruner):
    """The method with `importance="attention"` (the tower attention each token receives, min-max normalised,
    for Eq. 1's global-token cosine): a configuration of `ours`, registered so that it is a row of its own."""

    def __init__(self, importance: str = "attention", **kwargs):
        super().__init__(importance=importance, **kwargs)

"""SparseVLM (Zhang et al., ICML 2025), v1.5: text-guided, progressive in-LLM pruning with recycling.

Pure functions for each part (rater selection, visual relevance, keep schedule, token recycling)
and the `sparsevlm` in-LLM pruner that composes them.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._common import ascending_layers, check_k, check_tensor, compute_dtype, gather_tokens, topk_lowest_index
from .base import LLMPruner
from .registry import register_pruner
from .types import LLMPrune

PRUNE_LAYERS = (2, 6, 15)
# v1.5 visual tokens kept after layers 2 / 6 / 15, by average budget, for LLaVA-1.5's 576 tokens.
SCHEDULE_V15 = {192: (300, 200, 110), 128: (303, 110, 36), 64: (66, 30, 17)}
_REFERENCE_TOKENS = 576
RECYCLE_FRACTION = 0.3
TOKENS_PER_CLUSTER = 10


def rater_mask(visual: Tensor, text: Tensor) -> Tensor:
    """Which text tokens rate the visual tokens: `s = mean_v softmax_t(visual @ text^T)`,
    rater iff `s_t > mean_t s_t` (strict). visual `(..., V, D)`, text `(..., T, D)` -> `(..., T)` bool.
    Upstream uses the LLM input embeddings (projected visual tokens, word embeddings), unscaled."""
    check_tensor("visual", visual, 2, "(..., V, D)")
    check_tensor("text", text, 2, "(..., T, D)")
    if visual.shape[:-2] != text.shape[:-2] or visual.shape[-1] != text.shape[-1]:
        raise ValueError(
            f"visual {tuple(visual.shape)} and text {tuple(text.shape)} must share leading dims and the feature dim"
        )
    dt = compute_dtype(visual, text)
    score = (visual.to(dt) @ text.to(dt).transpose(-1, -2)).softmax(dim=-1).mean(dim=-2)  # (..., T)
    return score > score.mean(dim=-1, keepdim=True)


def select_raters(visual: Tensor, text: Tensor) -> Tensor:
    """Rater positions (ascending) of `rater_mask` for one sample: visual `(V, D)` or `(1, V, D)`,
    text `(T, D)` or `(1, T, D)` -> `(R,)` long. Use `rater_mask` for batches."""
    mask = rater_mask(visual, text)
    if mask.dim() > 1 and math.prod(mask.shape[:-1]) != 1:
        raise ValueError(f"select_raters takes one sample (leading dims of size 1), got visual {tuple(visual.shape)}")
    return mask.reshape(-1).nonzero().squeeze(-1)


def visual_relevance(attn: Tensor, raters: Tensor) -> Tensor:
    """Relevance of each visual token: attention from the rater rows, mean over heads, then over
    raters. attn `(..., H, T, V)` (text rows x visual columns of a layer's attention
    probabilities); raters `(R,)` long positions or a `(..., T)` bool mask -> `(..., V)`."""
    check_tensor("attn", attn, 3, "(..., H, T, V)")
    heads = attn.to(compute_dtype(attn)).mean(dim=-3)  # (..., T, V)
    if raters.dtype == torch.bool:
        if raters.shape != heads.shape[:-1]:
            raise ValueError(f"raters mask must have shape {tuple(heads.shape[:-1])}, got {tuple(raters.shape)}")
        count = raters.sum(dim=-1, keepdim=True)
        if bool((count == 0).any()):
            raise ValueError("raters mask selects no text token for some sample")
        w = raters.to(heads.dtype).unsqueeze(-1)
        return (heads * w).sum(dim=-2) / count.to(heads.dtype)
    if raters.dim() != 1 or raters.numel() == 0:
        raise ValueError(f"raters must be a non-empty (R,) long tensor, got shape {tuple(raters.shape)}")
    if int(raters.min()) < 0 or int(raters.max()) >= heads.shape[-2]:
        raise ValueError(
            f"raters must lie in [0, {heads.shape[-2]}), got range [{int(raters.min())}, {int(raters.max())}]"
        )
    return heads[..., raters, :].mean(dim=-2)


def keep_schedule(num_tokens: int, keep: int) -> tuple[int, ...]:
    """Visual tokens kept after each layer of `PRUNE_LAYERS` for an average budget of `keep`.

    For 576 tokens and keep 192 / 128 / 64 this is the v1.5 table exactly. Otherwise the table
    whose budget fraction is nearest to `keep / num_tokens` is rescaled to it:
    `round(t * (keep / num_tokens) / (budget / 576) * num_tokens / 576)`, each in [1, num_tokens]
    (upstream has no rule for other budgets and raises KeyError).
    """
    keep = check_k(keep, num_tokens, "keep")
    if num_tokens == _REFERENCE_TOKENS and keep in SCHEDULE_V15:
        return SCHEDULE_V15[keep]
    frac = keep / num_tokens
    budget = min(SCHEDULE_V15, key=lambda b: (abs(b / _REFERENCE_TOKENS - frac), b))
    scale = frac / (budget / _REFERENCE_TOKENS) * num_tokens / _REFERENCE_TOKENS
    return tuple(min(num_tokens, max(1, round(t * scale))) for t in SCHEDULE_V15[budget])


def cluster_and_merge(x: Tensor, num_clusters: int) -> Tensor:
    """Density-peak clustering with k nearest neighbours (k = num_clusters), then a plain mean
    per cluster, as SparseVLM recycles tokens.

    `d_ij = ||x_i - x_j|| / sqrt(C)`; density `rho_i = exp(-mean of the k smallest d_ij^2)` (self
    included); `delta_i = min d_ij` over denser j (else `max d`); centres = top `rho * delta`;
    each token joins its nearest centre; cluster c -> `sum x_i / (|c| + 1e-6)`.
    x `(..., P, C)` -> `(..., num_clusters, C)` in centre order.
    Upstream breaks density ties with 1e-6 random noise; here j is denser than i if
    `rho_j > rho_i`, or equal with j < i, so the result is deterministic.
    """
    check_tensor("x", x, 2, "(..., P, C)")
    p, c = x.shape[-2:]
    num_clusters = check_k(num_clusters, p, "num_clusters")
    lead = x.shape[:-2]
    work = x.to(compute_dtype(x)).reshape(-1, p, c)
    dist = torch.cdist(work, work) / math.sqrt(c)  # (B, P, P)
    near = torch.topk(dist, num_clusters, dim=-1, largest=False).values
    density = (-(near**2).mean(dim=-1)).exp()  # (B, P)
    idx = torch.arange(p, device=x.device)
    denser = (density[:, None, :] > density[:, :, None]) | (
        (density[:, None, :] == density[:, :, None]) & (idx[None, :] < idx[:, None])
    )  # [b, i, j]: j is denser than i
    dist_max = dist.flatten(1).amax(dim=-1)[:, None, None]
    delta = torch.where(denser, dist, dist_max).amin(dim=-1)
    centres = topk_lowest_index(delta * density, num_clusters)  # (B, K)
    to_centre = torch.gather(dist, 1, centres.unsqueeze(-1).expand(-1, -1, p))  # (B, K, P)
    owner = to_centre.argmin(dim=1)  # (B, P)
    owner.scatter_(1, centres, torch.arange(num_clusters, device=x.device).expand_as(centres))
    sums = torch.zeros(work.shape[0], num_clusters, c, dtype=work.dtype, device=x.device)
    sums.scatter_add_(1, owner.unsqueeze(-1).expand(-1, -1, c), work)
    counts = torch.zeros(work.shape[0], num_clusters, dtype=work.dtype, device=x.device)
    counts.scatter_add_(1, owner, torch.ones_like(work[..., 0]))
    merged = sums / (counts + 1e-6).unsqueeze(-1)
    return merged.reshape(*lead, num_clusters, c).to(x.dtype)


def recycle_tokens(hidden: Tensor, relevance: Tensor) -> Tensor:
    """SparseVLM's token recycling of the pruned tokens: the `int(0.3 * P) + 1` most relevant
    (ties to the lowest index) are clustered into `int(n / 10) + 1` merged tokens
    (`cluster_and_merge`); the rest are dropped. hidden `(..., P, C)`, relevance `(..., P)` ->
    `(..., clusters, C)`."""
    check_tensor("hidden", hidden, 2, "(..., P, C)")
    check_tensor("relevance", relevance, 1, "(..., P)")
    if hidden.shape[:-1] != relevance.shape:
        raise ValueError(
            f"relevance {tuple(relevance.shape)} must match hidden {tuple(hidden.shape)} without its last dim"
        )
    p = hidden.shape[-2]
    n = min(p, int(p * RECYCLE_FRACTION) + 1)
    chosen = gather_tokens(hidden, topk_lowest_index(relevance, n))
    return cluster_and_merge(chosen, int(n / TOKENS_PER_CLUSTER) + 1)


def sparsevlm_stage(relevance: Tensor, hidden: Tensor, k: int, recycle: bool = True) -> tuple[Tensor, Tensor | None]:
    """One pruning stage: keep the top-`k` relevance (returned ascending) and recycle the rest.
    relevance `(..., V)`, hidden `(..., V, C)` -> keep `(..., k)`, recycled `(..., c, C)` or None."""
    check_tensor("relevance", relevance, 1, "(..., V)")
    v = relevance.shape[-1]
    k = check_k(k, v)
    order = topk_lowest_index(relevance, v)
    keep = order[..., :k].sort(dim=-1).values
    if not recycle or k == v:
        return keep, None
    pruned = order[..., k:]
    return keep, recycle_tokens(gather_tokens(hidden, pruned), torch.gather(relevance, -1, pruned))


@register_pruner("sparsevlm")
class SparseVLMPruner(LLMPruner):
    """SparseVLM v1.5: raters from the LLM input embeddings (text = everything after the last
    visual token), then after `layers` (upstream 2, 6 and 15) keep `keep_schedule` tokens by `visual_relevance`
    of that layer's attention and insert the recycled clusters after the kept visual tokens;
    positions are renumbered contiguously, as upstream v1.5 (`renumber=False`: the kept tokens keep
    their positions, as upstream v2.0; recycled clusters take the last kept visual token's).

    An LM too shallow for three stages (e.g. the zoo agent's 3 layers: `layers=[0, 1]`) takes one
    or two ascending layers; stage i then keeps the schedule's i-th count (an extension: upstream
    always prunes three times)."""

    def __init__(
        self, recycle: bool = True, layers: tuple[int, ...] | list[int] = PRUNE_LAYERS, renumber: bool = True, **kwargs
    ):
        super().__init__(**kwargs)
        self.recycle, self.renumber_positions = bool(recycle), bool(renumber)
        layers = tuple(layers)
        if not 1 <= len(layers) <= len(PRUNE_LAYERS) or not ascending_layers(layers):
            raise ValueError(
                f"layers must be 1 to {len(PRUNE_LAYERS)} ascending decoder layer indices >= 0 "
                f"(upstream {list(PRUNE_LAYERS)}), got {layers}"
            )
        self.llm_layers = layers

    def prepare_llm(self, inputs_embeds: Tensor, visual_index: Tensor, num_frames: int = 1) -> None:
        super().prepare_llm(inputs_embeds, visual_index, num_frames)
        text = inputs_embeds[:, int(visual_index[-1]) + 1 :]
        self.raters = rater_mask(inputs_embeds[:, visual_index], text)  # (B, T)
        self.schedule = self._stage_targets(int(visual_index.numel()), self.budget)

    def _stage_targets(self, num_tokens: int, keep: int) -> tuple[int, ...]:
        """`keep_schedule`'s counts for this pruner's stages (its first `len(layers)`)."""
        return keep_schedule(num_tokens, keep)[: len(self.llm_layers)]

    def visual_counts(self, visual_tokens: int, num_frames: int = 1) -> tuple[int, ...]:
        schedule = self._stage_targets(visual_tokens, self.keep_for(visual_tokens // num_frames) * num_frames)
        counts, v = [], visual_tokens
        for target in schedule:
            k = max(1, min(target, v - 1))
            if self.recycle and k < v:
                n = min(v - k, int((v - k) * RECYCLE_FRACTION) + 1)
                k += int(n / TOKENS_PER_CLUSTER) + 1
            counts.append(k)
            v = k
        return tuple(counts)

    def prune_in_llm(self, layer: int, attn: Tensor, hidden: Tensor, visual_index: Tensor) -> LLMPrune:
        if layer not in self.llm_layers:
            raise ValueError(f"sparsevlm prunes after layers {self.llm_layers}, got layer {layer}")
        t = self.raters.shape[1]
        if attn.shape[2] != t:
            raise ValueError(f"sparsevlm needs the attention rows of the {t} text tokens, got {attn.shape[2]} rows")
        v = int(visual_index.numel())
        rel = visual_relevance(attn[..., visual_index], self.raters)  # (B, V)
        k = max(1, min(self.schedule[self.llm_layers.index(layer)], v - 1))
        keep, extra = sparsevlm_stage(rel, hidden[:, visual_index], k, self.recycle)
        return LLMPrune(keep, extra)

"""FastV (Chen et al., ECCV 2024): drop the visual tokens the last token attends to least, at LLM layer K."""

from __future__ import annotations

from torch import Tensor

from ._common import check_k, check_tensor, compute_dtype, topk_lowest_index
from .base import LLMPruner
from .registry import register_pruner
from .types import LLMPrune


def fastv_scores(attn: Tensor, visual_index: Tensor) -> Tensor:
    """Attention from the last query position to each visual token, averaged over heads.

    attn `(..., H, Q, L)` (softmax probabilities, rows = queries, the last row is the last token),
    visual_index `(V,)` key positions of the visual tokens -> `(..., V)`.
    """
    check_tensor("attn", attn, 3, "(..., H, Q, L)")
    length = attn.shape[-1]
    if visual_index.numel() == 0 or int(visual_index.min()) < 0 or int(visual_index.max()) >= length:
        raise ValueError(f"visual_index must be non-empty positions in [0, {length}), got {visual_index.tolist()[:8]}")
    last = attn[..., -1, :][..., visual_index]  # (..., H, V)
    return last.to(compute_dtype(attn)).mean(dim=-2)


def fastv_select(scores: Tensor, k: int) -> Tensor:
    """The `k` visual tokens with the highest FastV score, descending; ties to the lowest index.
    scores `(..., V)` -> `(..., k)` long."""
    check_tensor("scores", scores, 1, "(..., V)")
    return topk_lowest_index(scores, check_k(k, scores.shape[-1]))


@register_pruner("fastv")
class FastVPruner(LLMPruner):
    """FastV: after decoder layer K-1 (0-indexed; layers 0..K-1 see every token) keep the
    per-frame budget of visual tokens by `fastv_scores` of that layer's attention, in their
    original order and positions (upstream: `fast_v_agg_layer` K = 2)."""

    layer_setting = "agg_layer"

    def __init__(self, agg_layer: int = 2, **kwargs):
        super().__init__(**kwargs)
        if isinstance(agg_layer, bool) or not isinstance(agg_layer, int) or agg_layer < 1:
            raise ValueError(f"agg_layer must be an int >= 1 (FastV's K), got {agg_layer!r}")
        self.agg_layer = agg_layer
        self.llm_layers = (agg_layer - 1,)

    def visual_counts(self, visual_tokens: int, num_frames: int = 1) -> tuple[int, ...]:
        return (min(self.keep_for(visual_tokens // num_frames) * num_frames, visual_tokens),)

    def prune_in_llm(self, layer: int, attn: Tensor, hidden: Tensor, visual_index: Tensor) -> LLMPrune:
        if layer not in self.llm_layers:
            raise ValueError(f"fastv prunes after layer {self.llm_layers[0]} only, got layer {layer}")
        scores = fastv_scores(attn, visual_index)
        keep = fastv_select(scores, min(self.budget, visual_index.numel()))
        return LLMPrune(keep.sort(dim=-1).values)

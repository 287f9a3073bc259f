"""FasterVLM (Zhang et al., arXiv 2024): keep the patches that the vision tower's [CLS] query attends to most."""

from __future__ import annotations

from torch import Tensor

from ._common import check_k, check_tensor, compute_dtype, topk_lowest_index
from .base import FramePruner
from .registry import register_pruner


def fastervlm_select(cls_attention: Tensor, k: int) -> Tensor:
    """Keep the `k` patches the [CLS] query attends to most: `top-k_i mean_h a[h, i]`.

    cls_attention `(..., H, N)`: the [CLS] row of the tower's attention at its select layer, patch
    keys only (`attentions[-2][:, :, 0, 1:]` for LLaVA), per head -> `(..., k)` long indices,
    ascending (upstream turns the top-k into a mask). Ties go to the lowest index. Budget: `k` is a
    count (official `visual_token_num`; LightCompress `round(N * (1 - rate))`). SigLIP has no
    [CLS]: pass a proxy such as `vispruner.siglip_attention_scores` with H = 1.

    Differences from upstream `encode_images` (Theia-4869/FasterVLM): the head mean is taken in
    float32 (float64 for float64 input) instead of the tower's dtype (fp16 there), summing the heads
    in order (`mean(dim=1)` can round equal columns differently by position); ties are broken by
    index instead of by `torch.topk`'s unspecified order.
    """
    check_tensor("cls_attention", cls_attention, 2, "(..., H, N)")
    k = check_k(k, cls_attention.shape[-1])
    heads = cls_attention.to(compute_dtype(cls_attention)).unbind(dim=-2)
    score = sum(heads) / len(heads)  # (..., N) summed head by head: equal columns get equal scores
    return topk_lowest_index(score, k).sort(dim=-1).values


@register_pruner("fastervlm")
class FasterVLMPruner(FramePruner):
    """FasterVLM on each frame: the `k` tokens of highest [CLS] attention, before the projector.

    SigLIP has no [CLS]: the [CLS] row is proxied by the attention each token receives in the tower's
    last layer (`TokenBatch.attention`, VisPruner's SigLIP signal), one head. History frames are
    pruned alike, per frame (`history_budget: per_frame`, FasterVLM's own rule) or pooled."""

    requires = ("attention",)

    def signal(self, features: Tensor, global_token: Tensor, attention: Tensor | None) -> Tensor | None:
        return attention

    def choose(self, features: Tensor, signal: Tensor | None, k: int) -> Tensor:
        return fastervlm_select(signal.unsqueeze(-2), k)  # (B, 1, M): one head

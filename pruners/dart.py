"""DART (Wen et al., 2025), "Stop Looking for Important Tokens in Multimodal Language Models: Duplication Matters More"."""

from __future__ import annotations

import torch
from torch import Tensor

from ._common import check_int, check_tensor, compute_dtype, cosine, topk_lowest_index
from .base import LLMPruner
from .registry import register_pruner
from .types import LLMPrune


def _check_pivots(pivot_image: object, pivot_text: object) -> tuple[int, int]:
    pivot_image = check_int("pivot_image", pivot_image, 0)
    pivot_text = check_int("pivot_text", pivot_text, 0)
    if pivot_image + pivot_text < 1:
        raise ValueError(f"pivot_image + pivot_text must be >= 1, got {pivot_image} + {pivot_text}")
    return pivot_image, pivot_text


def dart_token_topk(keep: int, pivot_image: int = 4, pivot_text: int = 4) -> int:
    """DART's per-pivot count for a budget of `keep` image tokens: `keep // (pivot_image + pivot_text)`.

    729 -> 218 / 146 / 72 gives 27 / 18 / 9, so `dart_select` keeps 220 / 148 / 76 tokens (the
    `pivot_image` pivots come on top). Upstream: official `max_num_trunction // 8` (default 128 -> 16),
    LightCompress `int(N * (1 - ratio) / 8)` (its `dart.yml` `reduction_ratio: 0.7778` gives 15 on 576 tokens,
    124 kept, not the official 132). A keep below `pivot_image + pivot_text` gives 0 (only the image pivots are
    kept).
    """
    pivot_image, pivot_text = _check_pivots(pivot_image, pivot_text)
    return check_int("keep", keep, 1) // (pivot_image + pivot_text)


def dart_select(
    hidden: Tensor,
    keys: Tensor,
    image_start: int,
    image_len: int,
    token_topk: int,
    pivot_image: int = 4,
    pivot_text: int = 4,
) -> Tensor:
    """Duplication-aware selection: keep the image tokens least similar to a few pivot tokens.

    hidden `(L, D)`: the LLM's final norm applied to the input of layer K; keys `(L, Dk)`: layer
    K-1's post-RoPE keys, heads concatenated. The image is `[image_start, image_start + image_len)`,
    the text every position after it. Returns `(pivot_image + (pivot_image + pivot_text) *
    token_topk,)` long kept image positions relative to `image_start`, ascending.

    Pivots: the `pivot_image` image and the `pivot_text` text positions with the largest key L1 norm
    `n_i = sum_d |keys_id|` (descending, ties to the lowest position). The image pivots are kept
    and leave the candidate pool `C` (the other image positions). Then, for each pivot `p` in the
    iteration order of the CPython set `set(image_pivots + text_pivots)` of absolute positions
    (upstream quirk, kept: ints iterate by `position mod table size`, 32 slots for 8 pivots, with
    probing, so the order depends on `image_start` and is in general neither the insertion nor the
    ascending order), the
    `token_topk` candidates with the smallest `cos(hidden_p, hidden_i)`, i in C, are kept and leave
    C (ties to the lowest position; a zero vector has cosine 0). Text pivots are not returned.

    Raises `ValueError` when the pool is too small, `image_len - pivot_image < (pivot_image +
    pivot_text) * token_topk`, or there are fewer than `pivot_text` text positions (upstream's
    `topk` crashes in both cases). `token_topk = 0` keeps the image pivots only.

    Differences from upstream (ZichenWen1/DART, ModelTC/LightCompress `dart.py`): ties go to the
    lowest position (upstream: whatever `torch.topk` returns), and cosines within 64 ulps of 1
    count as 1 (`_common.snap_`); fp16/bf16 inputs are computed in
    float32 (upstream: in the model dtype); norms below 1e-8 are not clamped to 1e-8
    (`F.cosine_similarity`'s eps); one sample, no batch dimension (upstream reads batch row 0).
    """
    check_tensor("hidden", hidden, 2, "(L, D)")
    check_tensor("keys", keys, 2, "(L, Dk)")
    if hidden.dim() != 2 or keys.dim() != 2 or keys.shape[0] != hidden.shape[0]:
        raise ValueError(
            f"hidden (L, D) and keys (L, Dk) must be 2-D with the same L, got {tuple(hidden.shape)} "
            f"and {tuple(keys.shape)}"
        )
    length = hidden.shape[0]
    image_start = check_int("image_start", image_start, 0, length - 1)
    image_len = check_int("image_len", image_len, 1, length - image_start)
    pivot_image, pivot_text = _check_pivots(pivot_image, pivot_text)
    text_start = image_start + image_len
    if pivot_image > image_len:
        raise ValueError(f"pivot_image must be in [0, {image_len}] (image_len), got {pivot_image}")
    if pivot_text > length - text_start:
        raise ValueError(
            f"pivot_text must be in [0, {length - text_start}] (the text positions after the image), got {pivot_text}"
        )
    token_topk = check_int("token_topk", token_topk, 0)
    pool, need = image_len - pivot_image, (pivot_image + pivot_text) * token_topk
    if pool < need:
        raise ValueError(
            f"token_topk = {token_topk} needs (pivot_image + pivot_text) * token_topk = {need} candidates but the "
            f"pool has image_len - pivot_image = {pool}; token_topk must be in [0, {pool // (pivot_image + pivot_text)}]"
        )

    dt = compute_dtype(hidden, keys)
    norm = keys.to(dt).abs().sum(dim=-1)  # (L,) key L1 norms
    image_pivots = topk_lowest_index(norm[image_start:text_start], pivot_image)  # (pivot_image,) relative
    text_pivots = topk_lowest_index(norm[text_start:], pivot_text) + text_start  # (pivot_text,) absolute
    order = list(set((image_pivots + image_start).tolist() + text_pivots.tolist()))
    sim = cosine(hidden[order].to(dt), hidden[image_start:text_start].to(dt))  # (P, image_len)

    kept = torch.zeros(image_len, dtype=torch.bool, device=hidden.device)  # kept = out of the pool
    kept[image_pivots] = True
    for row in sim:
        pick = topk_lowest_index(-row.masked_fill(kept, float("inf")), token_topk)  # smallest cosines
        kept[pick] = True
    return kept.nonzero().squeeze(-1)


@register_pruner("dart")
class DARTPruner(LLMPruner):
    """DART in the LLM: after decoder `layer` (upstream K = 2: after layer index 1), `dart_select` on this
    prefill's sequence with the visual tokens as its image (every visual token of the call, memory and current
    frame, in order; text between visual spans is left out of the pivot pool) and the text after the last one
    as its text; `token_topk = dart_token_topk(budget)` with the per-frame budget times the frames (capped by
    the pool). Kept tokens keep their positions, as upstream (`position_ids = keep_indexs`); the caches of the
    layers up to `layer` keep every token. `keys` are layer `layer`'s post-RoPE keys of this prefill, KV heads
    concatenated; `normed` the LLM's final norm of its output."""

    layer_setting = "layer"

    attention_from = "keys"

    def __init__(self, layer: int = 1, pivot_image: int = 4, pivot_text: int = 4, **kwargs):
        super().__init__(**kwargs)
        self.llm_layers = (check_int("layer", layer, 0),)
        self.pivot_image, self.pivot_text = _check_pivots(pivot_image, pivot_text)

    def _counts(self, visual_tokens: int, budget: int) -> tuple[int, int]:
        """(image pivots, token_topk) for `visual_tokens` visual tokens and a budget of `budget`."""
        pivots = min(self.pivot_image, visual_tokens)
        per = pivots + self.pivot_text
        return pivots, min(budget // per, (visual_tokens - pivots) // per)

    def visual_counts(self, visual_tokens: int, num_frames: int = 1) -> tuple[int, ...]:
        budget = self.keep_for(visual_tokens // num_frames) * num_frames
        pivots, topk = self._counts(visual_tokens, budget)
        return (pivots + (pivots + self.pivot_text) * topk,)

    def prune_with_keys(
        self, layer: int, keys: Tensor, normed: Tensor, hidden: Tensor, visual_index: Tensor
    ) -> LLMPrune:
        """keys `(B, L, Dk)`, normed `(B, L, C)` over this prefill's L tokens, visual_index `(V,)`."""
        if layer not in self.llm_layers:
            raise ValueError(f"dart prunes after layer {self.llm_layers[0]}, got layer {layer}")
        v, length = int(visual_index.numel()), hidden.shape[1]
        start, end = int(visual_index[0]), int(visual_index[-1]) + 1
        dev = hidden.device
        order = torch.cat([torch.arange(start, device=dev), visual_index, torch.arange(end, length, device=dev)])
        pivots, topk = self._counts(v, self.budget)
        text = length - end
        kept = dart_select(
            normed[0, order], keys[0, order], start, v, topk, pivots, min(self.pivot_text, text)
        )  # fmt: skip
        return LLMPrune(kept[None])

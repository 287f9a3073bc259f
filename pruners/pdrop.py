"""PyramidDrop (Xing et al., CVPR 2025): rank and drop visual tokens at the end of each LLM stage."""

from __future__ import annotations

from torch import Tensor

from ._common import ascending_layers, check_k
from .base import LLMPruner
from .fastv import fastv_scores, fastv_select
from .registry import register_pruner
from .types import LLMPrune

# Upstream's `layer_list` [8, 16, 24] (rank & drop after those 1-indexed layers of a 32-layer LLaMA), 0-indexed.
PRUNE_LAYERS = (7, 15, 23)


def pdrop_targets(visual_tokens: int, budget: int, stages: int, stage_ratios: tuple[float, ...] | None = None):
    """Visual tokens kept after each of `stages` stages, from `visual_tokens` at the start.

    With `stage_ratios` (upstream's `image_token_ratio_list` without its leading 1.0): stage s keeps
    `floor(visual_tokens * stage_ratios[s] + 1e-9)`, upstream's `int` (the 1e-9 as in `keep_count`).
    Without: the pyramid that ends at `budget`, `lambda = (budget / visual_tokens) ** (1 / stages)`:
    stage s < S keeps `max(budget, floor(visual_tokens * lambda ** s + 1e-9))`, the last stage exactly
    `budget` (upstream's lambda = 0.5 over 3 stages ends at 12.5 %). Every target is at least 1.
    """
    if stage_ratios is not None:
        return tuple(max(1, int(visual_tokens * r + 1e-9)) for r in stage_ratios)
    lam = (budget / visual_tokens) ** (1.0 / stages)
    return tuple(max(1, budget, int(visual_tokens * lam**s + 1e-9)) for s in range(1, stages)) + (max(1, budget),)


@register_pruner("pdrop")
class PDropPruner(LLMPruner):
    """PyramidDrop: after each decoder layer of `layers` (upstream 8 / 16 / 24, 1-indexed, of 32:
    0-indexed 7, 15, 23) rank the visual tokens left by the attention of the last token (the last
    instruction token at inference) under the *next* layer's normalisation, query / key projections
    and RoPE, averaged over heads (`fastv_scores`), and keep the top `pdrop_targets` count (ties to
    the lowest index) in their original order; positions are renumbered contiguously afterwards, as
    upstream (`renumber=False`: the kept tokens keep theirs). `ratio` sets the last stage's count
    (the per-frame budget over all frames) and the geometric pyramid before it; `stage_ratios`
    gives upstream's per-stage shares instead (e.g. `[0.5, 0.25, 0.125]`).

    An LM shallower than upstream's takes other layers (the zoo agent's 3-layer LM: `layers=[0, 1]`,
    ranked with layers 1 and 2)."""

    attention_from = "next"

    def __init__(
        self,
        layers: tuple[int, ...] | list[int] = PRUNE_LAYERS,
        stage_ratios: tuple[float, ...] | list[float] | None = None,
        renumber: bool = True,
        **kwargs,
    ):
        super().__init__(**kwargs)
        layers = tuple(layers)
        if not layers or not ascending_layers(layers):
            raise ValueError(
                f"layers must be ascending decoder layer indices >= 0 (upstream {list(PRUNE_LAYERS)}), got {layers}"
            )
        if stage_ratios is not None:
            stage_ratios = tuple(float(r) for r in stage_ratios)
            if len(stage_ratios) != len(layers) or not all(0 < r <= 1 for r in stage_ratios):
                raise ValueError(
                    f"stage_ratios must hold one share in (0, 1] per layer of {list(layers)}, got {list(stage_ratios)}"
                )
            if list(stage_ratios) != sorted(stage_ratios, reverse=True):
                raise ValueError(f"stage_ratios must not increase from stage to stage, got {list(stage_ratios)}")
        self.llm_layers, self.stage_ratios, self.renumber_positions = layers, stage_ratios, bool(renumber)

    def _targets(self, visual_tokens: int, budget: int) -> tuple[int, ...]:
        return pdrop_targets(visual_tokens, budget, len(self.llm_layers), self.stage_ratios)

    def prepare_llm(self, inputs_embeds: Tensor, visual_index: Tensor, num_frames: int = 1) -> None:
        super().prepare_llm(inputs_embeds, visual_index, num_frames)
        self.targets = self._targets(int(visual_index.numel()), self.budget)

    def visual_counts(self, visual_tokens: int, num_frames: int = 1) -> tuple[int, ...]:
        counts, v = [], visual_tokens
        for target in self._targets(visual_tokens, self.keep_for(visual_tokens // num_frames) * num_frames):
            v = min(target, v)
            counts.append(v)
        return tuple(counts)

    def prune_in_llm(self, layer: int, attn: Tensor, hidden: Tensor, visual_index: Tensor) -> LLMPrune:
        if layer not in self.llm_layers:
            raise ValueError(f"pdrop prunes after layers {self.llm_layers}, got layer {layer}")
        v = int(visual_index.numel())
        k = check_k(min(self.targets[self.llm_layers.index(layer)], v), v)
        keep = fastv_select(fastv_scores(attn, visual_index), k)
        return LLMPrune(keep.sort(dim=-1).values)

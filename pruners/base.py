"""Pruner base classes: the budget settings and the current/history composition shared by methods.

A pre-LLM pruner (`FramePruner`) chooses tokens from the vision features; a method defines
`signal` (a per-token score from one frame's own signals) and `choose` (the selection rule over a
set of tokens). The base class applies them to the current frame and to the history frames, either
jointly over all `T * N` history tokens (`history_budget="pooled"`, `k * T` kept) or frame by frame
(`"per_frame"`, `k` per frame), and returns ascending indices.

A clip pruner (`ClipPruner`: the temporal methods DyCoke, FastVID, PruneVid, HoliTom, and MustDrop's
merging) works on the clip of history frames followed by the current frame at once and may merge tokens
across frames or keep a few more than the budget; its kept tokens are split back into current and history.

An in-LLM pruner (`LLMPruner`: SparseVLM, FastV, PDrop, DART) keeps every token before the LLM (`select` is the
identity) and lists in `llm_layers` the decoder layers whose attention the backend must hand to it; a
two-stage method (PruneVid, HoliTom, MustDrop) selects before the LLM and prunes again in it (`LLMStage`).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor

from ._common import check_fraction, compute_dtype, cosine, gather_tokens
from .budget import keep_count
from .types import LLMPrune, Selection, TokenBatch

HISTORY_BUDGETS = ("pooled", "per_frame")


class Pruner:
    """Budget settings common to every pruner: `ratio` removed (or explicit `keep` per frame)."""

    name: ClassVar[str] = ""
    requires: ClassVar[tuple[str, ...]] = ()
    llm_layers: ClassVar[tuple[int, ...]] = ()
    projected: ClassVar[bool] = False  # selects on the projector's outputs (its upstream inputs are LLM-space)
    needs_pooler: bool = False  # its global token must be the tower's pooling-head output (`ours` importance=pooler)
    renumber_positions: ClassVar[bool] = False  # in the LLM: tokens after a pruning layer get contiguous positions
    decode_layer: int | None = None  # a decode-time selection of the visual KV before this decoder layer (DyCoke)

    def __init__(self, ratio: float = 0.9, keep: int | None = None, history_budget: str = "pooled", seed: int = 0):
        self.ratio = check_fraction("ratio", ratio, high_open=True)
        if keep is not None and (isinstance(keep, bool) or not isinstance(keep, int) or keep < 1):
            raise ValueError(f"keep must be an int >= 1 or None, got {keep!r}")
        if history_budget not in HISTORY_BUDGETS:
            raise ValueError(f"history_budget must be one of {HISTORY_BUDGETS}, got {history_budget!r}")
        self.keep = keep
        self.history_budget = history_budget
        self.seed = int(seed)

    @property
    def in_llm(self) -> bool:
        """Whether it acts inside the LLM (an in-LLM stage in `llm_layers`, or a decode-time selection)."""
        return bool(self.llm_layers) or self.decode_layer is not None

    def keep_for(self, num_tokens: int) -> int:
        """Kept tokens per frame of `num_tokens` (see `pruners.budget.keep_count`)."""
        return keep_count(num_tokens, self.ratio, self.keep)

    def reset(self) -> None:
        """Start of an episode: drop any per-episode state."""

    def start_decode(self) -> None:
        """A prefill ended (with `decode_layer` set): the next `decode_select` is the first of its decoding."""

    def decode_select(self, attention: Tensor) -> Tensor | None:
        """With `decode_layer` set, at each decode step: the step's query's head-mean attention at layer
        `decode_layer - 1` to the last prefill's V visual keys `(V,)` -> the visual positions `(k,)` that layers
        `decode_layer`.. attend to at this step, or None (all of them)."""
        raise NotImplementedError

    def select(self, batch: TokenBatch) -> Selection:
        missing = [f for f in self.requires if getattr(batch, f) is None]
        if batch.history is not None and "attention" in self.requires and batch.history_attention is None:
            missing.append("history_attention")
        if missing:
            raise ValueError(f"pruner {self.name!r} needs TokenBatch fields {missing}, which are None")
        return self._select(batch)

    def _select(self, batch: TokenBatch) -> Selection:
        return Selection.full(batch)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, ratio={self.ratio}, keep={self.keep}, "
            f"history_budget={self.history_budget!r})"
        )


def merge_into_kept(features: Tensor, kept: Tensor) -> Tensor:
    """Token merging (the paper's "w/ merge" ablation): every pruned token is averaged into the kept
    token it is most cosine-similar to (ties: the lowest position in `kept`).

    features `(B, M, D)`, kept `(B, k)` -> `(B, k, D)`: kept token c becomes
    `(f_c + sum_{i assigned to c} f_i) / (1 + |assigned to c|)`, in the dtype of `features`.
    """
    b, m, d = features.shape
    work = features.to(compute_dtype(features))
    sim = cosine(work, gather_tokens(work, kept))  # (B, M, k)
    owner = sim.argmax(dim=-1)  # (B, M)
    slot = torch.arange(kept.shape[1], device=kept.device).expand_as(kept)
    owner.scatter_(1, kept, slot)  # a kept token owns itself
    sums = torch.zeros(b, kept.shape[1], d, dtype=work.dtype, device=work.device)
    sums.scatter_add_(1, owner.unsqueeze(-1).expand(b, m, d), work)
    counts = torch.zeros(b, kept.shape[1], dtype=work.dtype, device=work.device)
    counts.scatter_add_(1, owner, torch.ones_like(owner, dtype=work.dtype))
    return (sums / counts.unsqueeze(-1)).to(features.dtype)


class FramePruner(Pruner):
    """A pruner that selects from the vision features with a per-frame `signal` and a `choose` rule."""

    merge: bool = False

    def signal(self, features: Tensor, global_token: Tensor, attention: Tensor | None) -> Tensor | None:
        """Per-token score of each frame: features `(..., N, D)` -> `(..., N)`, or None."""
        return None

    def choose(self, features: Tensor, signal: Tensor | None, k: int) -> Tensor:
        """Pick `k` of the `M` tokens: features `(B, M, D)`, signal `(B, M)` -> `(B, k)` indices."""
        raise NotImplementedError

    def history_signal(self, history: Tensor, signal: Tensor | None, current_kept: Tensor) -> Tensor | None:
        """Adjust the history signal `(B, T, N)` given the kept current features `(B, k, D)`."""
        return signal

    def pick(self, features: Tensor, signal: Tensor | None, k: int) -> tuple[Tensor, Tensor | None]:
        """`(B, M, D)` -> ascending kept indices `(B, k)` and their tokens `(B, k, D)` when they
        are not the plain kept features (merging), else None."""
        kept = self.choose(features, signal, k).sort(dim=-1).values
        return kept, merge_into_kept(features, kept) if self.merge else None

    def _select(self, batch: TokenBatch) -> Selection:
        b, n, d = batch.features.shape
        t = batch.num_history
        k = self.keep_for(n)
        if k == n:
            return Selection.full(batch)
        sig = self.signal(batch.features, batch.global_token, batch.attention)
        kept, tokens = self.pick(batch.features, sig, k)
        sel = Selection(kept, current_tokens=tokens)
        if t == 0:
            return sel
        hist_sig = self.signal(batch.history, batch.history_global, batch.history_attention)
        hist_sig = self.history_signal(batch.history, hist_sig, gather_tokens(batch.features, sel.current))
        if self.history_budget == "pooled":  # one selection over all T*N history tokens
            flat_sig = None if hist_sig is None else hist_sig.flatten(1, 2)
            sel.history, sel.history_tokens = self.pick(batch.history.flatten(1, 2), flat_sig, k * t)
            return sel
        frame_sig = None if hist_sig is None else hist_sig.flatten(0, 1)
        per, tokens = self.pick(batch.history.flatten(0, 1), frame_sig, k)  # (B*T, k)
        offsets = (torch.arange(t, device=per.device) * n).repeat(b).unsqueeze(-1)  # (B*T, 1)
        sel.history = (per + offsets).reshape(b, t * k)
        sel.history_tokens = None if tokens is None else tokens.reshape(b, t * k, d)
        return sel


class ClipPruner(Pruner):
    """A pruner over the whole clip: the history frames (oldest first) followed by the current frame.

    A method defines `clip`; `_select` hands it each sample's `F = T + 1` frames and splits the kept
    flat indices `frame * N + token` into the current frame's (`frame = T`) and the history's. The
    per-frame budget is `keep_for(N)`; each method states how its own budget parameter follows from it.
    The current frame may keep no token of its own when a method merged all of them into tokens it
    reports at an earlier frame (PruneVid's and HoliTom's static tokens); its `current` is then `(B, 0)`.
    """

    def clip(
        self, frames: Tensor, attention: Tensor | None, global_token: Tensor, k: int, grid: tuple[int, int] | None
    ) -> tuple[Tensor, Tensor | None]:
        """frames `(F, N, D)`, attention `(F, N)` or None, global_token `(F, D)`, k kept per frame ->
        kept `(K,)` ascending flat indices and their tokens `(K, D)` (None: the kept features as they are)."""
        raise NotImplementedError

    def _select(self, batch: TokenBatch) -> Selection:
        b, n, d = batch.features.shape
        t = batch.num_history
        k = self.keep_for(n)
        if k == n:
            return Selection.full(batch)
        frames = batch.features[:, None] if t == 0 else torch.cat([batch.history, batch.features[:, None]], dim=1)
        glob = batch.global_token[:, None]
        if t:
            glob = torch.cat([batch.history_global, glob], dim=1)  # (B, F, D)
        att = None if batch.attention is None else batch.attention[:, None]
        if att is not None and t:
            att = torch.cat([batch.history_attention, att], dim=1)  # (B, F, N)
        cur, hist, cur_tok, hist_tok = [], [], [], []
        for i in range(b):
            kept, tokens = self.clip(frames[i], None if att is None else att[i], glob[i], k, batch.grid)
            now = kept >= t * n
            cur.append(kept[now] - t * n)
            hist.append(kept[~now])
            if tokens is not None:
                cur_tok.append(tokens[now])
                hist_tok.append(tokens[~now])
        if len({c.numel() for c in cur}) > 1 or len({h.numel() for h in hist}) > 1:
            raise ValueError(f"pruner {self.name!r} kept different token counts across the batch; use B = 1")
        return Selection(
            torch.stack(cur),
            torch.stack(hist) if t else None,
            torch.stack(cur_tok) if tokens is not None else None,
            torch.stack(hist_tok) if tokens is not None and t else None,
        )


def sort_kept(kept: Tensor, tokens: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """Kept flat indices `(K,)` in a method's own output order -> ascending, tokens `(K, D)` alike."""
    kept, order = kept.sort()
    return kept, None if tokens is None else tokens[order]


class LLMStage(Pruner):
    """The in-LLM interface the layer runner calls: after each decoder layer in `llm_layers` it hands the
    pruner that layer's attention rows (or keys) and output. `prepare_llm` starts each prefill and fixes
    the budget. `renumber_positions`: whether the tokens after a pruning layer get contiguous positions
    (SparseVLM v1.5) or keep theirs (FastV). `attention_from`: `"layer"`, the pruning layer's own
    attention (FastV, SparseVLM), `"next"`, the attention the next layer's normalisation and query / key
    projections give over the pruning layer's output (PyramidDrop's ranking), `"unmasked"`, the pruning
    layer's attention from its pre-RoPE queries and keys over this prefill without the causal mask
    (PruneVid's), or `"keys"`: no attention; the backend calls `prune_with_keys` with the layer's post-RoPE
    keys and the LLM's final norm of its output (DART). `cropped_layers(layer)`: the earlier layers whose
    cached entries of this prefill are cut to the tokens that survive the prune after `layer` (PruneVid,
    MustDrop; by default none: each layer caches the tokens it saw).

    `LLMPruner` is the in-LLM-only case; a two-stage method (PruneVid, HoliTom, MustDrop) is a `ClipPruner`
    that is an `LLMStage` too, its in-LLM stage on when `llm_layers` is not empty.
    """

    attention_from: ClassVar[str] = "layer"
    layer_setting: ClassVar[str] = "layers"  # the constructor setting that places `llm_layers` (error messages)

    def prepare_llm(self, inputs_embeds: Tensor, visual_index: Tensor, num_frames: int = 1) -> None:
        """Start a prefill. inputs_embeds `(B, L, C)`; visual_index `(V,)` ascending positions of the
        visual tokens (`num_frames` frames of equal size); the text is everything after the last one."""
        v = int(visual_index.numel())
        if num_frames < 1 or v == 0 or v % num_frames:
            raise ValueError(f"the {v} visual tokens must be a positive multiple of num_frames ({num_frames})")
        if int(visual_index[-1]) + 1 >= inputs_embeds.shape[1]:
            raise ValueError(f"pruner {self.name!r} needs text tokens after the last visual token")
        self.budget = self.keep_for(v // num_frames) * num_frames

    def visual_counts(self, visual_tokens: int, num_frames: int = 1) -> tuple[int, ...]:
        """Visual tokens left after each layer of `llm_layers` when a prefill starts with
        `visual_tokens` of `num_frames` frames (merged tokens included): the shapes FLOP counts need."""
        raise NotImplementedError

    def cropped_layers(self, layer: int) -> tuple[int, ...]:
        """Layers (<= `layer`) whose cache entries of this prefill keep only the tokens left after `layer`'s prune."""
        return ()

    def prune_in_llm(self, layer: int, attn: Tensor, hidden: Tensor, visual_index: Tensor) -> LLMPrune:
        """Prune the visual tokens at `visual_index` `(V,)` after decoder `layer`. attn
        `(B, H, T, L)`: that layer's (or, with `attention_from = "next"`, the next layer's) attention
        probabilities from the T text tokens after the last visual token to all L tokens of this
        prefill; hidden `(B, L, C)`: the layer's output."""
        raise NotImplementedError

    def prune_with_keys(
        self, layer: int, keys: Tensor, normed: Tensor, hidden: Tensor, visual_index: Tensor
    ) -> LLMPrune:
        """`prune_in_llm` for `attention_from = "keys"`: keys `(B, L, Dk)`, the layer's post-RoPE keys of this
        prefill's L tokens with the KV heads concatenated; normed `(B, L, C)`, the LLM's final norm of the
        layer's output `hidden` `(B, L, C)`."""
        raise NotImplementedError


class LLMPruner(LLMStage):
    """A pruner that acts inside the LLM only: every token enters it (`select` is the identity), and the
    budget is `keep` per frame times the number of frames among the visual tokens (`prepare_llm`)."""


class MeasuredLLMStage(LLMStage):
    """The in-LLM stage of a two-stage method, whose counts depend on the data: `visual_counts` gives the
    counts of the last prefill that started with as many visual tokens (FLOP counts of a measured call)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.measured: dict[int, tuple[int, ...]] = {}  # visual tokens in -> counts after each layer

    def prepare_llm(self, inputs_embeds: Tensor, visual_index: Tensor, num_frames: int = 1) -> None:
        if int(visual_index[-1]) + 1 >= inputs_embeds.shape[1]:
            raise ValueError(f"pruner {self.name!r} needs text tokens after the last visual token")
        self.visual_in = int(visual_index.numel())
        self.counts: list[int] = []

    def record(self, kept: int) -> None:
        """After each of its layers: `kept` visual tokens are left."""
        self.counts.append(kept)
        if len(self.counts) == len(self.llm_layers):
            self.measured[self.visual_in] = tuple(self.counts)

    def visual_counts(self, visual_tokens: int, num_frames: int = 1) -> tuple[int, ...]:
        counts = self.measured.get(visual_tokens)
        if counts is None:
            raise ValueError(
                f"pruner {self.name!r} keeps a data-dependent number of tokens in the LLM; run a prefill with "
                f"{visual_tokens} visual tokens first (measured: {sorted(self.measured)})"
            )
        return counts

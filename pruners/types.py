"""The data a pruner receives (`TokenBatch`) and returns (`Selection`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ._common import check_tensor, gather_tokens


def _check_signal(name: str, x: Tensor | None, shape: tuple[int, ...]) -> None:
    if x is None:
        return
    check_tensor(name, x, 1, str(shape))
    if tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")


@dataclass
class TokenBatch:
    """Visual tokens of one decision step, before the projector.

    features: current frame `(B, N, D)`; global_token `(B, D)` (default: mean of the patches,
    since SigLIP has no CLS token); attention `(B, N)`: attention each patch receives in the
    vision tower's last layer (needed by VisPruner / VisionZip). history: `(B, T, N, D)` with
    history_global `(B, T, D)` and history_attention `(B, T, N)` alike. text `(B, L, D_text)`:
    instruction embeddings, for text-guided pruners. grid `(H, W)` with `H * W == N`.
    """

    features: Tensor
    global_token: Tensor | None = None
    attention: Tensor | None = None
    history: Tensor | None = None
    history_global: Tensor | None = None
    history_attention: Tensor | None = None
    text: Tensor | None = None
    grid: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        check_tensor("features", self.features, 3, "(B, N, D)")
        if self.features.dim() != 3:
            raise ValueError(f"features must have shape (B, N, D), got {tuple(self.features.shape)}")
        b, n, d = self.features.shape
        if self.global_token is None:
            self.global_token = self.features.mean(dim=1)
        _check_signal("global_token", self.global_token, (b, d))
        _check_signal("attention", self.attention, (b, n))
        if self.history is not None:
            check_tensor("history", self.history, 4, "(B, T, N, D)")
            if self.history.dim() != 4 or (self.history.shape[0], *self.history.shape[2:]) != (b, n, d):
                raise ValueError(f"history must have shape (B={b}, T, N={n}, D={d}), got {tuple(self.history.shape)}")
            t = self.history.shape[1]
            if self.history_global is None:
                self.history_global = self.history.mean(dim=2)
            _check_signal("history_global", self.history_global, (b, t, d))
            _check_signal("history_attention", self.history_attention, (b, t, n))
        elif self.history_global is not None or self.history_attention is not None:
            raise ValueError("history_global / history_attention given without history")
        if self.text is not None:
            check_tensor("text", self.text, 3, "(B, L, D_text)")
            if self.text.dim() != 3 or self.text.shape[0] != b:
                raise ValueError(f"text must have shape (B={b}, L, D_text), got {tuple(self.text.shape)}")
        if self.grid is not None:
            h, w = self.grid
            if h * w != n:
                raise ValueError(f"grid {self.grid} does not match N={n} tokens (H * W must equal N)")

    @property
    def num_history(self) -> int:
        return 0 if self.history is None else self.history.shape[1]


@dataclass
class Selection:
    """Kept tokens, in their original (frame, row, column) order.

    current: `(B, k)` ascending indices into the current frame's N tokens. history: `(B, K)`
    ascending flat indices `frame * N + token` into the T*N history tokens, or None.
    current_tokens / history_tokens: `(B, k, D)` / `(B, K, D)` features that replace the gathered
    kept features (token merging), or None when the kept features are used as they are.
    """

    current: Tensor
    history: Tensor | None = None
    current_tokens: Tensor | None = None
    history_tokens: Tensor | None = None

    @staticmethod
    def full(batch: TokenBatch) -> "Selection":
        """Keep every token (what `ratio = 0` gives)."""
        b, n, _ = batch.features.shape
        device = batch.features.device
        cur = torch.arange(n, device=device).expand(b, n)
        hist = None
        if batch.history is not None:
            hist = torch.arange(batch.num_history * n, device=device).expand(b, -1)
        return Selection(cur, hist)

    def gather(self, batch: TokenBatch) -> tuple[Tensor, Tensor | None]:
        """The kept features: current `(B, k, D)` and history `(B, K, D)` (or None)."""
        cur = self.current_tokens
        if cur is None:
            cur = gather_tokens(batch.features, self.current)
        hist = self.history_tokens
        if hist is None and self.history is not None:
            hist = gather_tokens(batch.history.flatten(1, 2), self.history)
        return cur, hist


@dataclass
class LLMPrune:
    """What an in-LLM pruner returns at one decoder layer, for the visual span of the sequence.

    keep: `(B, k)` ascending indices into the current visual span (the layer's output is
    gathered at these). extra: `(B, c, C)` hidden states inserted right after the kept visual
    tokens (SparseVLM's recycled clusters), or None. tokens: `(B, k, C)` hidden states that replace
    the kept tokens' (HoliTom's merged tokens), or None.
    """

    keep: Tensor
    extra: Tensor | None = None
    tokens: Tensor | None = None

"""Per-episode frame store: every frame goes through the vision tower at most once."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from .vision import resize_frame, to_pixels


@dataclass
class FrameTokens:
    """Vision features of V frames `(V, N, D)` and the attention each patch receives `(V, N)` (or None)."""

    features: Tensor
    attention: Tensor | None = None


class FrameCache:
    """Holds an episode's frames (resized uint8, lossless w.r.t. the preprocessing, or a callable that renders
    one when first needed) and the features of those already encoded; `tokens(indices)` encodes only the
    missing ones, in one batch."""

    def __init__(self, encode: Callable[[Tensor], tuple[Tensor, Tensor | None]], image_size: int):
        self.encode, self.image_size = encode, image_size
        self.clear()

    def clear(self) -> None:
        self.frames: list[np.ndarray | Callable[[], np.ndarray]] = []
        self.encoded: dict[int, tuple[Tensor, Tensor | None]] = {}

    def require_attention(self) -> None:
        """Forget encodings made without the attention signal (a new pruner reads it)."""
        self.encoded = {i: e for i, e in self.encoded.items() if e[1] is not None}

    def __len__(self) -> int:
        return len(self.frames)

    def add(self, rgb: np.ndarray | Callable[[], np.ndarray]) -> int:
        """Store a frame `(H, W, 3)` uint8, or a zero-argument callable that returns one when the frame is
        first read (a frame the model never reads is never rendered); returns its index."""
        self.frames.append(rgb if callable(rgb) else resize_frame(rgb, self.image_size))
        return len(self.frames) - 1

    def frame(self, i: int) -> np.ndarray:
        """Frame `i`, resized (rendered now if it was deferred)."""
        if callable(self.frames[i]):
            self.frames[i] = resize_frame(self.frames[i](), self.image_size)
        return self.frames[i]

    def tokens(self, indices: list[int]) -> FrameTokens:
        if not indices or min(indices) < 0 or max(indices) >= len(self.frames):
            raise ValueError(f"frame indices must lie in [0, {len(self.frames)}), got {indices}")
        missing = sorted(set(indices) - set(self.encoded))
        if missing:
            with torch.no_grad():
                feats, att = self.encode(to_pixels([self.frame(i) for i in missing]))
            for row, i in enumerate(missing):
                self.encoded[i] = (feats[row], None if att is None else att[row])
        feats = torch.stack([self.encoded[i][0] for i in indices])
        atts = [self.encoded[i][1] for i in indices]
        # frames encoded for a pruner that does not read attention have none: then nobody needs it
        return FrameTokens(feats, None if any(a is None for a in atts) else torch.stack(atts))

"""SigLIP vision tower as StreamVLN / NaVILA use it, plus the frame preprocessing.

StreamVLN deletes the last encoder layer and the head of SigLIP-so400m and takes the last remaining
hidden state (= `hidden_states[-2]` of the full tower, before `post_layernorm`). `SiglipTower` is
built with the already-truncated depth, so its encoder output is that feature.
"""

from __future__ import annotations

import copy
import functools

import numpy as np
import torch
from PIL import Image
from torch import Tensor, nn
from transformers import SiglipVisionConfig, SiglipVisionModel

from .compat import siglip_body


def resize_frame(rgb: np.ndarray, size: int) -> np.ndarray:
    """Bicubic resize of the whole frame to `size x size` (no crop), uint8 `(H, W, 3)` in and out,
    as SigLIP's image processor does with PIL."""
    if not (isinstance(rgb, np.ndarray) and rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.dtype == np.uint8):
        got = f"{type(rgb).__name__} {getattr(rgb, 'shape', '')} {getattr(rgb, 'dtype', '')}"
        raise ValueError(f"frame must be a uint8 RGB array of shape (H, W, 3), got {got}")
    if rgb.shape[:2] == (size, size):
        return rgb
    return np.asarray(Image.fromarray(rgb).resize((size, size), Image.BICUBIC))


def to_pixels(frames: np.ndarray | list[np.ndarray]) -> Tensor:
    """Resized uint8 frames `(V, S, S, 3)` -> pixel values `(V, 3, S, S)` in [-1, 1] (x / 255, mean =
    std = 0.5)."""
    x = torch.from_numpy(np.ascontiguousarray(np.stack(frames))).permute(0, 3, 1, 2).float()
    return (x / 255.0 - 0.5) / 0.5


@functools.lru_cache(maxsize=8)
def window_mask(grid: int, radius: int, dtype: torch.dtype, device=None) -> Tensor:
    """Additive attention mask `(1, 1, N, N)`, N = grid * grid (row-major patches): 0 where key patch
    j is within `radius` rows and columns of query patch i (a (2 r + 1)^2 window), the dtype's
    minimum elsewhere. Cached (the same for every frame; built as a normal tensor even under
    `torch.inference_mode`, so later autograd can use it); callers must not modify it."""
    with torch.inference_mode(False):
        rc = torch.stack(torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij"), -1).reshape(-1, 2)
        near = (rc[:, None, :] - rc[None, :, :]).abs().amax(-1) <= radius  # (N, N)
        mask = torch.zeros(near.shape, dtype=dtype, device=device)
        return mask.masked_fill(~near.to(device), torch.finfo(dtype).min)[None, None]


ATTENTIONS = ("sdpa", "eager")  # the tower's attention: torch's fused kernel, or the authors' (eager) math


class SiglipTower(nn.Module):
    """`SiglipVisionModel` whose encoder output (before `post_layernorm`) is the frame feature;
    `skip_last=True` stops one layer earlier (`hidden_states[-2]` of a stock tower, as NaVILA).
    `window` (patches; None: global attention, as SigLIP) restricts every encoder layer's attention
    to the patches within that many rows and columns (`window_mask`): tokens that stay local. `attention`:
    `sdpa` or `eager` (the authors' SigLIP; in bfloat16 the two differ by about one ulp of a feature); None keeps
    the config's own.

    `encode(pixels, attention=True)` also returns the attention each patch receives in the last
    layer run (mean over heads and queries, VisPruner's SigLIP signal), computed eagerly for that
    layer only.
    """

    def __init__(
        self,
        config: SiglipVisionConfig,
        skip_last: bool = False,
        window: int | None = None,
        attention: str | None = None,
    ):
        super().__init__()
        if window is not None and (isinstance(window, bool) or not isinstance(window, int) or window < 0):
            raise ValueError(f"vision window must be None or an int >= 0 (patches), got {window!r}")
        if attention is not None:
            if attention not in ATTENTIONS:
                raise ValueError(f"vision attention must be one of {', '.join(ATTENTIONS)}, got {attention!r}")
            config = copy.copy(config)
            config._attn_implementation = attention
        self.config = config
        self.skip_last = skip_last
        self.window = window
        self.vision_tower = SiglipVisionModel(config)

    def encode(self, pixels: Tensor, attention: bool = False) -> tuple[Tensor, Tensor | None]:
        """pixels `(V, 3, S, S)` -> features `(V, N, D)` and, if asked, attention scores `(V, N)`."""
        vm = siglip_body(self.vision_tower)
        h = vm.embeddings(pixels.to(vm.embeddings.patch_embedding.weight.dtype))
        mask = None
        if self.window is not None:
            mask = window_mask(self.config.image_size // self.config.patch_size, self.window, h.dtype, h.device)
        layers = vm.encoder.layers[:-1] if self.skip_last else vm.encoder.layers
        for layer in layers[:-1]:
            out = layer(h, mask)
            h = out[0] if isinstance(out, tuple) else out
        scores = self._received_attention(layers[-1], h, mask) if attention else None
        out = layers[-1](h, mask)
        return (out[0] if isinstance(out, tuple) else out), scores

    @staticmethod
    def _received_attention(layer: nn.Module, h: Tensor, mask: Tensor | None = None) -> Tensor:
        attn = layer.self_attn
        x = layer.layer_norm1(h)
        v, n, _ = x.shape
        q = attn.q_proj(x).view(v, n, attn.num_heads, attn.head_dim).transpose(1, 2)
        k = attn.k_proj(x).view(v, n, attn.num_heads, attn.head_dim).transpose(1, 2)
        logits = (q @ k.transpose(-1, -2)).float() * attn.scale  # (V, H, N, N)
        probs = torch.softmax(logits if mask is None else logits + mask.float(), dim=-1)
        return probs.mean(dim=-2).mean(dim=-2)

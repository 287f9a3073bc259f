"""FLOPs of one decision step of a backend (FLOPs = 2 x multiply-adds).

`step_flops(backend, preset, visual_tokens, text_tokens)` counts with
`torch.utils.flop_counter.FlopCounterMode`: matrix products, convolutions and SDPA (counted over
the full L x L score matrix, as the kernels compute it). Every preset, `full` included, is built on
the meta device (no weights, no memory): on real CPU tensors SDPA dispatches to a flash kernel
FlopCounterMode does not see. `fvcore_flops` counts a module on real tensors with fvcore, adding
the SDPA handler fvcore lacks.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from models import backend_class
from pruners import LLMPruner, LLMStage, Pruner, TokenBatch, build_pruner


def memory_frames(model: nn.Module) -> int:
    """The memory frames of the profiled call: the model's `num_history` (NaVILA has none: StreamVLN's 8)."""
    return getattr(model, "num_history", 8)


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs of the matrix products, convolutions and attention `fn` runs."""
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        fn()
    return int(counter.get_total_flops())


def llm_prefill(lm: nn.Module, tokens: int | list[int], device: torch.device | str) -> torch.Tensor:
    """Prefill of `tokens` positions through every decoder layer (or `tokens[i]` into layer i, for
    pruning inside the LLM), logits for the last position only (as generation computes them).
    Rotary tables are placeholders: FLOPs do not depend on their values."""
    cfg = lm.config
    layers = lm.model.layers
    lengths = [tokens] * len(layers) if isinstance(tokens, int) else list(tokens)
    if len(lengths) != len(layers):
        raise ValueError(f"tokens must give one length per decoder layer ({len(layers)}), got {len(lengths)}")
    head_dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // cfg.num_attention_heads
    h = None
    for layer, n in zip(layers, lengths):
        h = torch.zeros(1, n, cfg.hidden_size, device=device)  # shapes, not values, set the count
        rope = (torch.zeros(1, n, head_dim, device=device),) * 2
        h = layer(h, attention_mask=None, position_embeddings=rope)
    return lm.lm_head(lm.model.norm(h[:, -1]))


def prefill_lengths(pruner: Pruner | None, depth: int, visual_tokens: int, other_tokens: int, num_frames: int = 1):
    """Tokens entering each of `depth` decoder layers: all of them, and for an in-LLM pruner the
    non-visual tokens plus `visual_counts` after each of its layers."""
    lengths, v = [], visual_tokens
    counts = dict(zip(pruner.llm_layers, pruner.visual_counts(visual_tokens, num_frames))) if pruner else {}
    for layer in range(depth):
        lengths.append(other_tokens + v)
        v = counts.get(layer, v)
    return lengths


def step_flops(
    backend: str,
    preset: str,
    visual_tokens: int,
    text_tokens: int,
    pruner: str | Pruner | None = None,
    num_frames: int = 1,
    model: nn.Module | None = None,
) -> dict:
    """FLOPs of one step: `vision` (the tower on one new frame; history frames come from the
    cache), `projector` (on `visual_tokens` tokens), `llm` (prefill of `visual_tokens +
    text_tokens`; with an in-LLM pruner or stage (FastV, SparseVLM, PruneVid's, ...) the layers after each of
    its pruning layers see the fewer tokens it keeps, `num_frames` frames setting its budget; a two-stage
    method's counts are those of its last prefill with `visual_tokens` visual tokens), `pruner` (a
    vision-side pruner's selection on random features of the backend's shapes: current frame +
    the model's memory frames; in-LLM selections are not counted), `total`. `model`: count on this
    instance's shapes (a loaded checkpoint) instead of the preset's, built on the meta device."""
    cls = backend_class(backend)
    for name, v in (("visual_tokens", visual_tokens), ("text_tokens", text_tokens), ("num_frames", num_frames)):
        if not isinstance(v, int) or v < (1 if name == "num_frames" else 0):
            raise ValueError(f"{name} must be an int >= {1 if name == 'num_frames' else 0}, got {v!r}")
    p = build_pruner(pruner) if isinstance(pruner, str) else pruner
    if model is None:
        device = torch.device("meta")
        with device:
            model = cls.from_preset(preset)
    else:
        device = next(model.parameters()).device
    vcfg = model.vision.config
    pixels = torch.zeros(1, 3, vcfg.image_size, vcfg.image_size, device=device)
    out = {"vision": count_flops(lambda: model.vision.encode(pixels))}
    if backend == "navila":  # mlp_downsample: LayerNorm + MLP on 4 patches per token
        x = torch.zeros(visual_tokens, 4 * vcfg.hidden_size, device=device)
        out["projector"] = count_flops(lambda: model.mm_projector.layers[1:](x))
    else:
        x = torch.zeros(visual_tokens, vcfg.hidden_size, device=device)
        out["projector"] = count_flops(lambda: model.mm_projector(x))
    in_llm = p if isinstance(p, LLMStage) and p.llm_layers and visual_tokens else None
    depth = len(model.llm.model.layers)
    lengths = prefill_lengths(in_llm, depth, visual_tokens, text_tokens, num_frames)
    out["llm"] = count_flops(lambda: llm_prefill(model.llm, lengths, device))
    out["pruner"] = 0
    if p is not None and not isinstance(p, LLMPruner) and p.name != "none":  # a vision-side selection, on its inputs
        side = vcfg.image_size // vcfg.patch_size
        dim = model.llm.config.hidden_size if p.projected else vcfg.hidden_size
        gen = torch.Generator().manual_seed(0)
        t = memory_frames(model)
        batch = TokenBatch(
            torch.randn(1, side * side, dim, generator=gen),
            attention=torch.rand(1, side * side, generator=gen),
            history=torch.randn(1, t, side * side, dim, generator=gen),
            history_attention=torch.rand(1, t, side * side, generator=gen),
            text=torch.randn(1, 16, dim, generator=gen) if "text" in p.requires else None,  # a 16-token instruction
            grid=(side, side),
        )
        out["pruner"] = count_flops(lambda: p.select(batch))
    out["total"] = sum(out.values())
    return out


def fvcore_flops(module: nn.Module, inputs: tuple) -> tuple[int, dict]:
    """FLOPs of `module(*inputs)` on real tensors with fvcore (its multiply-adds x 2), counting
    `aten::scaled_dot_product_attention` (2 products of `L x S x d` per head), which fvcore skips.
    Returns the total and fvcore's unsupported-operator counts."""
    from fvcore.nn import FlopCountAnalysis

    def sdpa(inputs, outputs):
        q, k = inputs[0].type().sizes(), inputs[1].type().sizes()
        *batch, length, dim = q
        return 2 * int(torch.tensor(batch).prod()) * length * k[-2] * dim

    analysis = FlopCountAnalysis(module, inputs).set_op_handle("aten::scaled_dot_product_attention", sdpa)
    analysis.unsupported_ops_warnings(False).uncalled_modules_warnings(False)
    return 2 * int(analysis.total()), dict(analysis.unsupported_ops())

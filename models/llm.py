"""Layer-by-layer prefill and decode of a transformers Qwen2 / Llama causal LM, so that in-LLM
pruners (SparseVLM, FastV, PyramidDrop, DART, the in-LLM stages of PruneVid, HoliTom and MustDrop) can cut
visual tokens after chosen decoder layers during prefill.

Every backend path runs through `LayerwiseLM`, so the unpruned and the pruned runs share one
numerical path. Layers keep their own KV caches: after a pruning layer, later layers cache fewer
tokens, and a pruner may cut earlier layers' entries of the prefill too (`LLMStage.cropped_layers`).
Positions either stay the original ones (FastV) or are renumbered contiguously per layer
from that layer's cache length (SparseVLM v1.5, whose decode uses each layer's cache length).
`hidden_at` is the training-time forward that runs the last layer only at the rows a loss reads.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from transformers import DynamicCache
from transformers.models.llama.modeling_llama import rotate_half

from pruners import LLMStage, Pruner

from .compat import cache_argument


def check_llm_pruner(pruner, depth: int) -> None:
    """An in-LLM pruner must prune after a layer that has layers after it; a decode-time selection must come
    before a layer of the LLM that has one before it."""
    if isinstance(pruner, LLMStage) and pruner.llm_layers and max(pruner.llm_layers) >= depth - 1:
        raise ValueError(
            f"pruner {pruner.name!r} prunes after decoder layers {pruner.llm_layers}, but the LLM has "
            f"{depth} layers (valid: 0..{depth - 2}); set pruner.{pruner.layer_setting} for this model "
            "(+experiment=zoo_agent sets the zoo agent's)"
        )
    if pruner.decode_layer is not None and not 1 <= pruner.decode_layer <= depth - 1:
        raise ValueError(
            f"pruner {pruner.name!r} selects the visual KV before decoder layer {pruner.decode_layer}, but the LLM "
            f"has {depth} layers (valid: 1..{depth - 1}); set pruner.kv_layer for this model"
        )


def _repeat_kv(x: Tensor, groups: int) -> Tensor:
    return x if groups == 1 else x.repeat_interleave(groups, dim=1)


def _rotate(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """RoPE on `(1, heads, L, hd)` with `cos` / `sin` `(1, L, hd)`."""
    return x * cos.unsqueeze(1) + rotate_half(x) * sin.unsqueeze(1)


def _probabilities(q: Tensor, k: Tensor, scaling: float, rows: Tensor, past: int) -> Tensor:
    """Causal softmax of rotated queries `(1, H, T, hd)` at prefill rows `rows` over keys
    `(1, kv_heads, S, hd)` (the first `past` from earlier calls), float32; `(1, H, T, S - past)`."""
    k = _repeat_kv(k, q.shape[1] // k.shape[1])
    scores = (q @ k.transpose(-1, -2)).float() * scaling  # (1, H, T, S)
    allowed = torch.arange(k.shape[2], device=k.device)[None, :] <= (past + rows)[:, None]
    return scores.masked_fill(~allowed, float("-inf")).softmax(dim=-1)[..., past:]


def _causal_mask(config, past: int, length: int, like: Tensor) -> Tensor | None:
    """Additive causal mask `(1, 1, L, past + L)` for `length` queries after `past` cached keys (works
    for sdpa and eager); None for one query, and None for SDPA on an empty cache, so it takes its fused
    causal kernel."""
    if length == 1 or (past == 0 and config._attn_implementation == "sdpa"):
        return None
    keys = torch.arange(past + length, device=like.device)
    allowed = keys[None, :] <= (past + torch.arange(length, device=like.device))[:, None]
    mask = torch.zeros(allowed.shape, dtype=like.dtype, device=like.device)
    return mask.masked_fill_(~allowed, float("-inf"))[None, None]


class LayerwiseLM:
    """Runs `lm.model.layers` one by one with an explicit causal mask and per-layer positions."""

    def __init__(self, lm: nn.Module):
        self.lm = lm
        self.model = lm.model
        self.layers = lm.model.layers
        self.next_position = 0
        self.decode_visual: Tensor | None = None

    def reset(self) -> None:
        """Start of a window: positions count from 0 again (the caller drops the cache)."""
        self.next_position = 0
        self.decode_visual = None  # the last prefill's visual positions in the cache

    def _decode_mask(
        self, pruner, layer: nn.Module, idx: int, h_in: Tensor, cache: DynamicCache, pos: Tensor
    ) -> Tensor | None:
        """A decode step's additive mask `(1, 1, 1, S)` over the S cached keys for the layers from
        `pruner.decode_layer` on: the visual keys `decode_select` leaves out get -inf (None: all kept). Its input
        is layer `idx`'s head-mean attention of the step's query to the last prefill's visual keys."""
        length = cache.get_seq_length(idx)
        attn = layer.self_attn
        x = layer.input_layernorm(h_in)
        q = attn.q_proj(x).view(1, 1, -1, attn.head_dim).transpose(1, 2)
        cos, sin = self.model.rotary_emb(x, pos)
        probs = _probabilities(
            _rotate(q, cos, sin), cache.layers[idx].keys, attn.scaling, pos.new_tensor([length - 1]), 0
        )
        kept = pruner.decode_select(probs[0, :, 0, self.decode_visual].mean(dim=0))  # (V,) -> (k,) or None
        if kept is None:
            return None
        mask = torch.zeros(1, 1, 1, length, dtype=h_in.dtype, device=h_in.device)
        mask[..., self.decode_visual] = float("-inf")
        mask[..., self.decode_visual[kept]] = 0.0
        return mask

    def _text_attention(
        self, layer: nn.Module, idx: int, h_in: Tensor, cache: DynamicCache, pos: Tensor, rows: Tensor, past: int
    ) -> Tensor:
        """Attention probabilities `(1, H, T, L)` of the query rows `rows` over this prefill's
        tokens at layer `idx`, from that layer's cached (rotated) keys."""
        attn = layer.self_attn
        x = layer.input_layernorm(h_in[:, rows])
        q = attn.q_proj(x).view(1, rows.numel(), -1, attn.head_dim).transpose(1, 2)
        cos, sin = self.model.rotary_emb(x, pos[:, rows])
        return _probabilities(_rotate(q, cos, sin), cache.layers[idx].keys, attn.scaling, rows, past)

    def _unmasked_attention(self, layer: nn.Module, h_in: Tensor, rows: Tensor) -> Tensor:
        """Attention probabilities `(1, H, T, L)` of the query rows `rows` over this prefill's L tokens from
        layer's pre-RoPE queries and keys of its input `h_in` `(1, L, C)`, without the causal mask (PruneVid's)."""
        attn = layer.self_attn
        x = layer.input_layernorm(h_in)
        q = attn.q_proj(x[:, rows]).view(1, rows.numel(), -1, attn.head_dim).transpose(1, 2)
        k = attn.k_proj(x).view(1, x.shape[1], -1, attn.head_dim).transpose(1, 2)
        k = _repeat_kv(k, q.shape[1] // k.shape[1])
        return ((q @ k.transpose(-1, -2)).float() * attn.scaling).softmax(dim=-1)

    def _next_attention(
        self, idx: int, h: Tensor, cache: DynamicCache, pos: Tensor, rows: Tensor, renumber: bool
    ) -> Tensor:
        """Attention probabilities `(1, H, T, L)` that layer `idx + 1` would give the query rows
        `rows` over layer `idx`'s output `h` `(1, L, C)` before any of it is pruned: its input
        normalisation, query and key projections and RoPE at the positions it would use (`pos`, or
        contiguous after its cache when positions are renumbered), plus its cached keys of earlier
        calls. The next layer's cache is left as it is."""
        nxt = self.layers[idx + 1]
        attn = nxt.self_attn
        past = cache.get_seq_length(idx + 1)
        if renumber:
            pos = torch.arange(past, past + h.shape[1], device=h.device)[None]
        x = nxt.input_layernorm(h)
        q = attn.q_proj(x[:, rows]).view(1, rows.numel(), -1, attn.head_dim).transpose(1, 2)
        k = attn.k_proj(x).view(1, h.shape[1], -1, attn.head_dim).transpose(1, 2)
        cos, sin = self.model.rotary_emb(x, pos)
        q, k = _rotate(q, cos[:, rows], sin[:, rows]), _rotate(k, cos, sin)
        if past:
            k = torch.cat([cache.layers[idx + 1].keys, k], dim=2)
        return _probabilities(q, k, attn.scaling, rows, past)

    @torch.no_grad()
    def forward(
        self,
        embeds: Tensor,
        cache: DynamicCache,
        pruner: Pruner | None = None,
        visual_index: Tensor | None = None,
        num_frames: int = 1,
        positions: Tensor | None = None,
    ) -> Tensor:
        """Prefill (or decode, for one token) `embeds` `(1, L, H)`, appending to `cache`; with an
        in-LLM pruner and `visual_index` `(V,)` the visual tokens are pruned after its layers; with a
        pruner's `decode_layer`, each decode step's layers from it attend to the visual keys of the last
        prefill that its `decode_select` keeps.
        `positions` `(L,)`: increasing offsets of the tokens from the window's next position (default
        `0..L-1`; gaps where pruned tokens would have been); the next call starts after the last.
        Returns the next-token logits `(1, vocab)` of the last position."""
        h = embeds
        n = h.shape[1]
        offsets = torch.arange(n, device=h.device) if positions is None else positions.to(h.device)
        pos = (self.next_position + offsets)[None]
        self.next_position += int(offsets[-1]) + 1
        decode_at = None if pruner is None else pruner.decode_layer
        if decode_at is not None and n > 1 and visual_index is not None:  # this prefill's visual keys, for decoding
            self.decode_visual = cache.get_seq_length(0) + visual_index
            pruner.start_decode()
        decoding = decode_at is not None and n == 1 and self.decode_visual is not None
        active = isinstance(pruner, LLMStage) and bool(pruner.llm_layers) and visual_index is not None and n > 1
        if active:
            pruner.prepare_llm(embeds, visual_index, num_frames)
            n_text = n - int(visual_index[-1]) - 1  # the text after the visual tokens is never pruned
            ids = torch.arange(n, device=h.device)  # each token's place in this prefill's input (-1: inserted)
            seen = {}  # layer -> (its cache length before this prefill, the ids it cached)
        renumber = pruner is not None and pruner.renumber_positions  # decode too: per-layer cache length
        rope, mask, key = None, None, None  # RoPE and the causal mask, shared by layers of one length and past
        previous_layer, previous_in = None, None  # the layer before this one and its input (decode-time selection)
        for idx, layer in enumerate(self.layers):
            past = cache.get_seq_length(idx)
            if renumber:
                pos = torch.arange(past, past + h.shape[1], device=h.device)[None]
            if key != (past, h.shape[1]) or renumber:
                key = (past, h.shape[1])
                rope, mask = self.model.rotary_emb(h, pos), _causal_mask(self.model.config, past, h.shape[1], h)
            if decoding and idx == decode_at:
                mask = self._decode_mask(pruner, previous_layer, idx - 1, previous_in, cache, pos)
            h_in = h
            h = layer(
                h,
                attention_mask=mask,
                position_ids=pos,
                **{cache_argument(type(layer)): cache},
                use_cache=True,
                position_embeddings=rope,
            )
            previous_layer, previous_in = layer, h_in
            if active:
                seen[idx] = (past, ids)
            if active and idx in pruner.llm_layers:
                rows = torch.arange(h.shape[1] - n_text, h.shape[1], device=h.device)
                if pruner.attention_from == "unmasked":
                    out = pruner.prune_in_llm(idx, self._unmasked_attention(layer, h_in, rows), h, visual_index)
                elif pruner.attention_from == "keys":
                    keys = cache.layers[idx].keys[:, :, past:]  # (B, H_kv, L, d) this prefill's, rotated
                    keys = keys.transpose(1, 2).flatten(2)  # (B, L, H_kv * d)
                    out = pruner.prune_with_keys(idx, keys, self.model.norm(h), h, visual_index)
                else:
                    if pruner.attention_from == "next":
                        attn = self._next_attention(idx, h, cache, pos, rows, renumber)
                    else:
                        attn = self._text_attention(layer, idx, h_in, cache, pos, rows, past)
                    out = pruner.prune_in_llm(idx, attn, h, visual_index)
                h, pos, visual_index, ids = _apply_prune(h, pos, visual_index, out, n_text, ids)
                for j in pruner.cropped_layers(idx):
                    _crop(cache, j, *seen[j], ids)
                key = None  # new positions
        return self.lm.lm_head(self.model.norm(h[:, -1]))


def hidden_at(lm: nn.Module, embeds: Tensor, positions: Tensor, rows: Tensor) -> Tensor:
    """Final-norm hidden states `(B, P, C)` of a causal Qwen2 / Llama LM's forward over `embeds`
    `(B, L, C)` at `positions` `(B, L)`, at the rows `rows` `(B, P)` only (training: the rows the loss
    reads). Every layer but the last runs over all tokens; the last computes keys and values for all
    of them and queries, attention and MLP at `rows` alone (causal: row `r` sees keys `0..r`), which
    is what `lm.model(...)` gives there, the same math up to float rounding."""
    base = lm.model
    last = base.layers[-1]
    attn = last.self_attn
    if getattr(attn, "sliding_window", None):
        raise ValueError(f"hidden_at needs full causal attention, got sliding_window={attn.sliding_window}")
    b, n, _ = embeds.shape
    causal = _causal_mask(base.config, 0, n, embeds)  # None for SDPA: its fused causal kernel, as `lm.model(...)`
    h = embeds
    for layer in base.layers[:-1]:
        h = layer(h, attention_mask=causal, position_ids=positions, position_embeddings=base.rotary_emb(h, positions))
    x = last.input_layernorm(h)  # (B, L, C)
    pick = rows[..., None].expand(-1, -1, x.shape[-1])  # (B, P, C)
    q = attn.q_proj(x.gather(1, pick)).view(b, rows.shape[1], -1, attn.head_dim).transpose(1, 2)
    k = attn.k_proj(x).view(b, n, -1, attn.head_dim).transpose(1, 2)  # (B, kv_heads, L, hd)
    v = attn.v_proj(x).view(b, n, -1, attn.head_dim).transpose(1, 2)
    cos, sin = base.rotary_emb(x, positions)  # (B, L, hd)
    at = rows[..., None].expand(-1, -1, cos.shape[-1])
    q, k = _rotate(q, cos.gather(1, at), sin.gather(1, at)), _rotate(k, cos, sin)
    allowed = torch.arange(n, device=rows.device) <= rows[:, None, :, None]  # (B, 1, P, L)
    dropout = attn.attention_dropout if lm.training else 0.0
    groups = q.shape[1] // k.shape[1]
    out = torch.nn.functional.scaled_dot_product_attention(
        q, _repeat_kv(k, groups), _repeat_kv(v, groups), attn_mask=allowed, dropout_p=dropout, scale=attn.scaling
    )  # (B, H, P, hd)
    h = h.gather(1, pick) + attn.o_proj(out.transpose(1, 2).reshape(b, rows.shape[1], -1))
    h = h + last.mlp(last.post_attention_layernorm(h))
    return base.norm(h)


def _crop(cache: DynamicCache, layer: int, past: int, cached: Tensor, ids: Tensor) -> None:
    """Cut `layer`'s cache entries of this prefill (after its first `past`; input ids `cached`) to the ids in `ids`."""
    entry = cache.layers[layer]
    keep = torch.cat([torch.arange(past, device=ids.device), past + torch.isin(cached, ids).nonzero().squeeze(-1)])
    entry.keys, entry.values = entry.keys[:, :, keep], entry.values[:, :, keep]


def _apply_prune(h: Tensor, pos: Tensor, visual_index: Tensor, out, n_text: int, ids: Tensor):
    """Keep the non-visual tokens and `visual_index[out.keep]`, in order (hidden states `out.tokens` for the
    kept ones where given); insert `out.extra` right before the trailing `n_text` text tokens. Returns the new
    hidden states, positions, visual index and input ids (-1 for inserted tokens)."""
    keep, extra = out.keep[0], out.extra
    n = h.shape[1]
    mask = torch.ones(n, dtype=torch.bool, device=h.device)
    mask[visual_index] = False
    kept_visual = visual_index[keep]
    mask[kept_visual] = True
    order = mask.nonzero().squeeze(-1)  # surviving positions, ascending
    is_visual = torch.zeros(n, dtype=torch.bool, device=h.device)
    is_visual[kept_visual] = True
    new_h, new_pos, new_ids = h[:, order], pos[:, order], ids[order]
    new_visual = is_visual[order].nonzero().squeeze(-1)
    if out.tokens is not None:
        new_h = new_h.clone()
        new_h[:, new_visual] = out.tokens.to(new_h.dtype)
    if extra is not None and extra.shape[1]:
        at = new_h.shape[1] - n_text
        c = extra.shape[1]
        new_h = torch.cat([new_h[:, :at], extra.to(new_h.dtype), new_h[:, at:]], dim=1)
        fill = new_pos[:, at - 1 : at].expand(-1, c)  # renumbered afterwards by the caller's next layer
        new_pos = torch.cat([new_pos[:, :at], fill, new_pos[:, at:]], dim=1)
        new_visual = torch.cat([new_visual, torch.arange(at, at + c, device=h.device)])
        new_ids = torch.cat([new_ids[:at], new_ids.new_full((c,), -1), new_ids[at:]])
    return new_h, new_pos, new_visual, new_ids

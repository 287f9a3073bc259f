"""MustDrop (Liu et al., arXiv 2024): multi-stage vision token dropping (vision encoding, prefill, decode)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._common import (
    ascending_layers,
    check_real,
    check_tensor,
    compute_dtype,
    gather_tokens,
    normalize,
    topk_lowest_index,
    unit_cosine,
)
from .base import ClipPruner, MeasuredLLMStage, sort_kept
from .registry import register_pruner
from .types import LLMPrune

# upstream's (global_thr, individual_thr) for LLaVA-1.5's 576 tokens kept to 192 / 128 / 64, by the share pruned
THRESHOLDS = {1 - 192 / 576: (0.001, 0.001), 1 - 128 / 576: (0.0012, 0.001), 1 - 64 / 576: (0.011, 0.01)}


def _check_pair(name: str, value: object) -> tuple[int, int]:
    """Check a (rows, cols) pair of positive ints."""
    ok = isinstance(value, (tuple, list)) and len(value) == 2
    ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value)
    if not ok:
        raise ValueError(f"{name} must be a pair of positive ints (rows, cols), got {value!r}")
    return int(value[0]), int(value[1])


def _window_layout(n: int, grid: object, window: object) -> tuple[int, int, int, int]:
    """Validate grid and window against N; return (H, W, ws_h, ws_w)."""
    if grid is None:
        side = math.isqrt(n)
        if side * side != n:
            raise ValueError(f"features must hold a square grid of tokens when grid is None, got N = {n}")
        h = w = side
    else:
        h, w = _check_pair("grid", grid)
        if h * w != n:
            raise ValueError(f"grid {grid!r} must multiply to the number of tokens N = {n}")
    ws_h, ws_w = _check_pair("window", window)
    if ws_h * ws_w < 2:
        raise ValueError(f"window must hold at least 2 tokens (upstream divides by m * (m - 1)), got {window!r}")
    if h % ws_h or w % ws_w:
        raise ValueError(f"window {window!r} must divide the token grid ({h}, {w}) in both dimensions")
    return h, w, ws_h, ws_w


def mustdrop_spatial_merge(
    features: Tensor,
    window: tuple[int, int] = (3, 3),
    threshold: float = 0.6,
    keep: int | None = None,
    grid: tuple[int, int] | None = None,
) -> tuple[Tensor, Tensor]:
    """MustDrop vision-encoding stage: merge the most uniform non-overlapping windows into one token.

    The (H, W) token grid (row-major; square `sqrt(N)` when `grid` is None) is cut into windows of
    `window = (ws_h, ws_w)`, `m = ws_h * ws_w` tokens each, numbered row-major; a window's score is
    its mean off-diagonal cosine `s_w = sum_{i != j in w} cos(f_i, f_j) / (m (m - 1))`. Budget: with
    `keep=None`, `r = #{w : s_w >= threshold}` (the threshold rounded to float32, as upstream's
    `torch.tensor(threshold)`), minimised over the leading (batch) dims as upstream;
    with `keep`, `r = (N - keep) // (m - 1)` (LightCompress `retained_tokens`), so `N - r (m - 1)`
    tokens remain (729 on 27 x 27 with 3 x 3: keep 218 / 145 -> r 63 / 73, 225 / 145 kept; keep
    below `N - (N / m)(m - 1)` = 81 raises: LightCompress merges every window for keep 74..80, leaving 81,
    and its top-k crashes below). The `r` top-scoring windows
    (descending, ties to the lowest window) each become their mean token, placed at their last
    (bottom-right) token's index; the tokens of the other windows follow unchanged, ascending.
    features `(..., N, D)` -> kept `(..., K)` long indices in that upstream order (merged windows by
    descending score, then the rest ascending) and tokens `(..., K, D)`, `K = N - r (m - 1)`.

    Differences from upstream `conditional_pooling` + `merge_wavg` (liuting20/MustDrop): no [CLS]
    is split off (SigLIP has none; pass CLIP's patch tokens only); applied to the tower's output
    features, as LightCompress's hook on the `select_layer` block (the authors merge after tower
    layer 0, threshold 0.8, and later layers see the merged tokens); rectangular grids are allowed
    (upstream asserts a square); ties go to the lowest window (upstream `topk` order); zero vectors
    have cosine 0 and norms below 1e-8 are not clamped; cosines within 64 ulps of 1 count as 1 and
    are summed in ascending order (windows holding the same tokens in any arrangement tie); with
    `keep` giving r = 0 nothing is merged (LightCompress falls back to the threshold then).
    """
    check_tensor("features", features, 2, "(..., N, D)")
    n, d = features.shape[-2:]
    h, w, ws_h, ws_w = _window_layout(n, grid, window)
    threshold = check_real("threshold", threshold, -1.0, 1.0)
    m, n_win = ws_h * ws_w, n // (ws_h * ws_w)
    if keep is not None:
        low = n - n_win * (m - 1)
        if isinstance(keep, Tensor) and keep.numel() == 1 and not keep.is_floating_point() and keep.dtype != torch.bool:
            keep = int(keep)
        if isinstance(keep, bool) or not isinstance(keep, int) or not low <= keep <= n:
            raise ValueError(
                f"keep must be an int in [{low}, {n}] (merging every {ws_h}x{ws_w} window leaves {low}), got {keep!r}"
            )
    lead = features.shape[:-2]
    dt = compute_dtype(features)
    x = features.to(dt).reshape(-1, h // ws_h, ws_h, w // ws_w, ws_w, d)
    x = x.transpose(2, 3).reshape(x.shape[0], n_win, m, d)  # (B, n_win, m, D) windows, row-major
    pos = torch.arange(n, device=features.device).view(h // ws_h, ws_h, w // ws_w, ws_w)
    pos = pos.transpose(1, 2).reshape(n_win, m)  # (n_win, m) token index of each window slot
    normed = normalize(x)
    sim = unit_cosine(normed, normed)  # (B, n_win, m, m)
    sim.diagonal(dim1=-2, dim2=-1).zero_()
    score = sim.flatten(-2).sort(dim=-1).values.sum(dim=-1) / (m * (m - 1))  # (B, n_win), order-free sum
    if keep is None:
        r = int((score >= float(torch.tensor(threshold, dtype=torch.float32))).sum(dim=-1).min())
    else:
        r = (n - keep) // (m - 1)
    b = x.shape[0]
    chosen = topk_lowest_index(score, r)  # (B, r) windows, descending score
    merged_idx = pos[chosen, m - 1]  # (B, r) last token of each chosen window
    merged = gather_tokens(x.sum(dim=-2), chosen) / m  # (B, r, D)
    rest = torch.ones(b, n_win, dtype=torch.bool, device=features.device)
    rest.scatter_(1, chosen, False)
    rest = rest[:, :, None].expand(b, n_win, m).flatten(1)  # (B, N) in window-slot order
    rest_idx = pos.flatten().expand(b, n)[rest].view(b, -1).sort(dim=-1).values  # (B, N - r m)
    flat = features.to(dt).reshape(b, n, d)
    kept = torch.cat([merged_idx, rest_idx], dim=1)
    tokens = torch.cat([merged, gather_tokens(flat, rest_idx)], dim=1).to(features.dtype)
    return kept.reshape(*lead, -1), tokens.reshape(*lead, -1, d)


def mustdrop_key_set(cls_attention: Tensor, keep_rate: float = 0.08) -> Tensor:
    """MustDrop key token set: the `ceil(keep_rate * N)` patches the [CLS] query attends to most.

    cls_attention `(..., H, N)`: the [CLS] row of the tower's last-layer attention (upstream:
    layer 23 of CLIP-L, on the spatially merged sequence, so positions index
    `mustdrop_spatial_merge`'s output order), patch keys only, per head -> `(..., ceil(keep_rate *
    N))` long positions in descending head-mean attention (upstream `topk`, sorted), ties to the
    lowest position. These tokens are never dropped by `mustdrop_prefill_select`. SigLIP has no
    [CLS]: pass a proxy (e.g. `vispruner.siglip_attention_scores` with H = 1).

    Differences from upstream `CLIPVisionModelAcc.custom_forward`: `keep_rate` is an argument
    (upstream hard-codes 0.08); the head mean is summed head by head in float32 (float64 for
    float64 input); ties are broken by position. LightCompress has no key set.
    """
    check_tensor("cls_attention", cls_attention, 2, "(..., H, N)")
    keep_rate = check_real("keep_rate", keep_rate, 0.0, 1.0)
    if keep_rate == 0.0:
        raise ValueError("keep_rate must be a number in (0, 1], got 0.0")
    n = cls_attention.shape[-1]
    heads = cls_attention.to(compute_dtype(cls_attention)).unbind(dim=-2)
    score = sum(heads) / len(heads)  # (..., N)
    return topk_lowest_index(score, min(n, math.ceil(keep_rate * n)))


def mustdrop_prefill_select(
    attention: Tensor, key_set: Tensor, global_thr: float = 1.0, individual_thr: float = 0.0
) -> tuple[Tensor, Tensor]:
    """MustDrop prefill stage (dual-attention filter) at one pruning layer.

    attention `(H, T, V)`: that layer's attention of the T text queries after the image to the V
    visual keys (`attn[0, :, s + V:, s:s + V]`, image at `[s, s + V)`); `a = mean_h attention`
    `(T, V)`. A visual token is dropped iff `sum_t a[t, v] < global_thr * sum_{t,v} a` and
    `max_t a[t, v] < individual_thr`; the kept set is the survivors united with `key_set (S,)`
    (positions in `[0, V)`). Returns (kept `(K,)` ascending visual positions, the key set as
    positions within `kept`, ascending). Upstream runs it in prefill after layers 2, 6, 10 and 14
    of the LLM, removing the dropped tokens from that layer's output, and passes the new key set
    on; the budget is adaptive (no count): README thresholds (global, individual) 0.001 / 0.001,
    0.0012 / 0.001, 0.011 / 0.01 for 192 / 128 / 64 tokens on LLaVA-1.5. Defaults 1.0 / 0.0 keep all.

    Decode stage: after prefill upstream cuts the KV cache of every layer from 2 on to the tokens
    that survive the last pruning layer (compose the stages' `kept`: `k0[k1[k2[k3]]]`), layers 0-1
    keep all; it is bookkeeping, not a selection of its own.

    Differences from upstream `dual_attention_filter` (liuting20/MustDrop): the head mean is summed
    head by head in float32 (float64 for float64 input); a one-token key set stays 1-D (upstream's
    `squeeze()` makes it 0-d and the next stage's `torch.cat` crashes). LightCompress has no
    prefill or decode stage for MustDrop.
    """
    check_tensor("attention", attention, 3, "(H, T, V)")
    if attention.dim() != 3:
        raise ValueError(f"attention must have shape (H, T, V) (exactly 3 dims), got shape {tuple(attention.shape)}")
    v = attention.shape[-1]
    if (
        not isinstance(key_set, Tensor)
        or key_set.dim() != 1
        or key_set.is_floating_point()
        or key_set.dtype == torch.bool
    ):
        shape = tuple(key_set.shape) if isinstance(key_set, Tensor) else type(key_set).__name__
        raise ValueError(f"key_set must be a 1-D integer tensor of positions in [0, {v}), got {shape}")
    if key_set.numel() and not (0 <= int(key_set.min()) and int(key_set.max()) < v):
        raise ValueError(f"key_set positions must be in [0, {v}) (the visual tokens), got {key_set.tolist()}")
    global_thr = check_real("global_thr", global_thr, 0.0, math.inf)
    individual_thr = check_real("individual_thr", individual_thr, 0.0, math.inf)
    heads = attention.to(compute_dtype(attention)).unbind(dim=0)
    a = sum(heads) / len(heads)  # (T, V)
    total = a.sum(dim=0)  # (V,)
    dropped = (total < total.sum() * global_thr) & (a.amax(dim=0) < individual_thr)
    key = torch.zeros(v, dtype=torch.bool, device=attention.device)
    key[key_set.to(attention.device)] = True
    kept_mask = ~dropped | key
    kept = kept_mask.nonzero().squeeze(-1)
    return kept, key[kept].nonzero().squeeze(-1)


@register_pruner("mustdrop")
class MustDropPruner(MeasuredLLMStage, ClipPruner):
    """MustDrop: its vision-encoding stage (spatial window merging) on each frame, then its prefill stage.

    Vision encoding, before the projector as LightCompress places it: `keep` = the per-frame budget, raised
    to the fewest tokens the windows allow (`N / m`: 81 of 729 with 3 x 3), so `N - r (m - 1) >= k` tokens
    are kept. `window: auto` takes upstream's 3 x 3 where the grid divides by 3 (SigLIP-384's 27 x 27) and
    2 x 2 otherwise (the zoo agent's 8 x 8).
    Prefill (after `llm_layers`: upstream's 2 / 6 / 10 / 14 in `conf/pruner/mustdrop.yaml`; empty or None:
    off): `mustdrop_prefill_select` at each, the key set (`mustdrop_key_set` with `keep_rate`, per frame)
    protected, on the received-attention proxy for the [CLS] row (a merged window: its tokens' mean).
    Thresholds `auto`: upstream's pair for the nearest of its pruned shares (192 / 128 / 64 of 576) to
    `1 - k / N`. Positions renumbered (`renumber`, upstream); after the last layer the cache entries of
    layers `llm_layers[0]`.. keep the survivors (the decode stage). The budget of the prefill stage is adaptive: the tables' kept counts are measured."""

    layer_setting = "llm_layers"

    def __init__(
        self,
        window: str | tuple[int, int] | list[int] = "auto",
        threshold: float = 0.6,
        llm_layers: list[int] | tuple[int, ...] | None = None,
        keep_rate: float = 0.08,
        global_thr: float | str = "auto",
        individual_thr: float | str = "auto",
        renumber: bool = True,
        **kwargs,
    ):
        super().__init__(**kwargs)
        if window != "auto":
            window = _check_pair("window", tuple(window) if isinstance(window, list) else window)
        self.window = window
        self.threshold = check_real("threshold", threshold, -1.0, 1.0)
        layers = tuple(llm_layers or ())
        if not ascending_layers(layers):
            raise ValueError(
                f"llm_layers must be ascending distinct ints >= 0 (or empty: no prefill stage), got {llm_layers!r}"
            )
        self.llm_layers = layers
        self.requires = ("attention",) if layers else ()
        self.keep_rate = check_real("keep_rate", keep_rate, 0.0, 1.0, low_open=True)
        self.thresholds = [
            v if v == "auto" else check_real(name, v, 0.0, math.inf)
            for name, v in (("global_thr", global_thr), ("individual_thr", individual_thr))
        ]
        self.renumber_positions = bool(renumber)
        self.key: Tensor | None = None  # the last clip's key set, positions among its kept tokens

    def clip(self, frames, attention, global_token, k, grid):
        f, n, _ = frames.shape
        window = self.window
        if window == "auto":
            side = 3 if all(g % 3 == 0 for g in grid or (math.isqrt(n),) * 2) else 2
            window = (side, side)
        least = n // (window[0] * window[1])
        kept, tokens = mustdrop_spatial_merge(frames, window, self.threshold, max(k, least), grid)  # (F, K)
        offsets = torch.arange(f, device=kept.device)[:, None] * n
        flat, tokens = sort_kept((kept + offsets).flatten(), tokens.flatten(0, 1))
        if self.llm_layers:
            key = (kept.gather(1, self._key_sets(kept, attention, window, grid)) + offsets).flatten()
            self.key = torch.searchsorted(flat, key.sort().values)
            pruned = 1 - k / n
            auto = THRESHOLDS[min(THRESHOLDS, key=lambda share: abs(share - pruned))]
            self.prefill_thresholds = tuple(a if v == "auto" else v for v, a in zip(self.thresholds, auto))
        return flat, tokens

    def _key_sets(self, kept: Tensor, attention: Tensor, window: tuple[int, int], grid) -> Tensor:
        """Each frame's key set `(F, S)`: places in its kept tokens `(F, K)` (merged windows first)."""
        f, n = attention.shape
        h, w, ws_h, ws_w = _window_layout(n, grid, window)
        att = attention.to(compute_dtype(attention))
        windows = att.view(f, h // ws_h, ws_h, w // ws_w, ws_w).mean(dim=(2, 4)).flatten(1)  # (F, n_win)
        r = (n - kept.shape[1]) // (ws_h * ws_w - 1)  # merged windows, listed first
        score = att.gather(1, kept)  # (F, K)
        rep = kept[:, :r]  # each merged window's last token
        score[:, :r] = windows.gather(1, (rep // w) // ws_h * (w // ws_w) + (rep % w) // ws_w)
        return mustdrop_key_set(score[:, None], self.keep_rate)  # one "head"

    def cropped_layers(self, layer: int) -> tuple[int, ...]:
        return tuple(range(self.llm_layers[0], layer + 1)) if layer == self.llm_layers[-1] else ()

    def prune_in_llm(self, layer: int, attn: Tensor, hidden: Tensor, visual_index: Tensor) -> LLMPrune:
        if layer == self.llm_layers[0]:
            if self.key is None or (self.key.numel() and int(self.key.max()) >= visual_index.numel()):
                raise ValueError(
                    "mustdrop's prefill stage needs the key set of its vision stage on this call's visual tokens; "
                    "call select on the clip first, with B = 1"
                )
            self.stage_key, self.key = self.key, None
        kept, self.stage_key = mustdrop_prefill_select(
            attn[0][..., visual_index], self.stage_key, *self.prefill_thresholds
        )
        self.record(kept.numel())
        return LLMPrune(kept[None])

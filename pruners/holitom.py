"""HoliTom (Shao et al., NeurIPS 2025): holistic token merging for video LLMs, outside and inside the LLM."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._common import (
    check_features_and_scores,
    check_int,
    check_real,
    check_tensor,
    compute_dtype,
    gather_tokens,
    normalize,
    snap_,
    topk_lowest_index,
    unit_cosine,
)
from .base import ClipPruner, MeasuredLLMStage, sort_kept
from .prunevid import _check_noise, _dpc_centers
from .registry import register_pruner
from .types import LLMPrune


def _static_windows(above: Tensor, max_window_size: int) -> tuple[list[tuple[int, int]], int]:
    """Upstream `select_static_windows`: split T frames into windows maximising the tokens saved.

    above `(T - 1, N)`: `cos(f_t,i, f_t+1,i) > tau`. A window [s, e] saves
    `(e - s) * #{i : above[s..e-1, i] all}`; dp over frames, a window of 2..max_window_size frames
    replacing the best split only when strictly better (so ties keep single frames / shorter windows).
    """
    t = above.shape[0] + 1
    saved = [[0] * t for _ in range(t)]
    for s in range(t - 1):
        run = torch.cumprod(above[s:].to(torch.long), dim=0).sum(dim=-1).tolist()  # statics of [s, s + 1 + j]
        for j, count in enumerate(run):
            saved[s][s + 1 + j] = (j + 1) * count
    dp, prev = [0] * t, [0] * t
    for i in range(t):
        best, best_start = (dp[i - 1] if i > 0 else 0), i
        for size in range(2, min(i + 1, max_window_size) + 1):
            j = i - size
            value = (dp[j] if j >= 0 else 0) + saved[j + 1][i]
            if value > best:
                best, best_start = value, j + 1
        dp[i], prev[i] = best, best_start
    windows, i = [], t - 1
    while i >= 0:
        windows.append((prev[i], i))
        i = prev[i] - 1
    return windows[::-1], dp[-1]


def _cluster_merge(x: Tensor, num: int, k: int, beta: float, noise: Tensor) -> tuple[Tensor, Tensor]:
    """Upstream `merge_tokens_by_clustering` after DPC-KNN: x `(B, M, C)` -> (centers `(B, num)`
    ascending, tokens `(B, num, C)`): every other token joins its nearest center (ties: the lower
    center); a center with members becomes `beta * center + (1 - beta) * mean(members)`."""
    centers, dist = _dpc_centers(x, num, min(k, num), noise)
    centers = centers.sort(dim=-1).values
    to_center = torch.gather(dist, 2, centers[:, None, :].expand(-1, dist.shape[1], -1))  # (B, M, num)
    assign = to_center.argmin(dim=-1)  # (B, M): first minimum -> lowest center
    member = torch.ones_like(assign, dtype=x.dtype).scatter_(1, centers, 0.0)  # (B, M) 1 for non-centers
    sums = torch.zeros(*centers.shape, x.shape[-1], dtype=x.dtype, device=x.device)
    sums.scatter_add_(1, assign[:, :, None].expand_as(x), x * member[:, :, None])
    counts = torch.zeros(centers.shape, dtype=x.dtype, device=x.device).scatter_add_(1, assign, member)
    center_tokens = gather_tokens(x, centers)
    merged = beta * center_tokens + (1 - beta) * sums / counts.clamp_min(1)[:, :, None]
    return centers, torch.where(counts[:, :, None] > 0, merged, center_tokens)


def holitom_select(
    features: Tensor,
    attention: Tensor,
    retain_ratio: float = 0.2,
    tau: float = 0.65,
    beta: float = 0.6,
    d: float = 0.0,
    k: int = 7,
    max_window_size: int = 1024,
    noise: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """HoliTom before the LLM: global temporal segmentation, static merge, attention/density merge.

    1. `s_ti = cos(f_t,i, f_t+1,i)`; `_static_windows` splits the T frames into windows maximising
       the saved tokens (a window [s, e] saves `(e - s)` per position with all `s_ti > tau`,
       t in [s, e)), R = total saved; `r = min(retain_ratio / ((T N - R) / (T N)), 1)`.
    2. A window of W >= 2 frames: static positions = all `s_ti > tau` in it (ascending), a static
       token = their mean over the W frames; `round(S * r)` DPC-KNN clusters (k = min(k, clusters)),
       centers ascending. A window of 1 frame has no static token.
    3. Each frame's M dynamic tokens: `n = ceil(M r)`, the `round(n (1 - d))` highest-attention
       ones (kept in position order), then `n - round(n (1 - d))` DPC-KNN clusters of the rest.
    DPC-KNN as `prunevid_select` (density noise `noise[t, i]`, a static set using its window's
    first frame row); a cluster is `beta * center + (1 - beta) * mean(others)` (the center alone
    when no other token joins; others join the nearest center, ties to the lower one).
    features `(T, N, D)`, attention `(T, N)` -> (kept `(K,)` long flat indices `frame * N + token`,
    tokens `(K, D)`), in upstream (non-grid) order: per window its static tokens, then each frame's
    dominant then contextual tokens; a cluster is reported at its center, a static token at the
    window's first frame. Budget: `retain_ratio` ~ kept / (T N); per-frame keep -> keep / N.

    Differences from upstream `LlavaMetaForCausalLM_holitom` (cokeshao/HoliTom; LightCompress
    `holitom.py`): distances in float64 for float64 input and exact (upstream: float32 `cdist`);
    ties by index (upstream `topk`); cosines snapped at 1 and 0 for zero vectors; the grid layout
    (`mm_newline_position == "grid"`: tokens sorted by position per frame, the static ones in the
    window's first frame, a newline token per non-empty row) is left to the caller; `d > 0` selects
    the contextual tokens' positions with the mask itself (upstream's `pos.masked_select(mask.unsqueeze(-1))`
    broadcasts to `(W, M, M)` and crashes whenever a frame has contextual tokens).
    """
    check_features_and_scores(features, attention, "attention")
    if features.dim() != 3:
        raise ValueError(f"features must have shape (T, N, D) (exactly 3 dims), got shape {tuple(features.shape)}")
    t, n, dim = features.shape
    retain_ratio = check_real("retain_ratio", retain_ratio, 0.0, 1.0, low_open=True)
    tau = check_real("tau", tau, -1.0, 1.0)
    beta = check_real("beta", beta, 0.0, 1.0)
    d = check_real("d", d, 0.0, 1.0)
    k = check_int("k", k, 1)
    max_window_size = check_int("max_window_size", max_window_size, 1)
    dt, dev = compute_dtype(features, attention), features.device
    x, attn = features.to(dt), attention.to(dt)
    noise = _check_noise("noise", noise, (t, n), dt, dev)
    normed = normalize(x)
    above = snap_((normed[:-1] * normed[1:]).sum(dim=-1)) > tau  # (T - 1, N)
    windows, saved = _static_windows(above, max_window_size)
    total = t * n
    r = min(retain_ratio / ((total - saved) / total), 1)
    pos = torch.arange(n, device=dev)
    kept, tokens = [], []
    for s, e in windows:
        w = e - s + 1
        static = above[s:e].all(dim=0) if w > 1 else torch.zeros(n, dtype=torch.bool, device=dev)
        spos, dpos = pos[static], pos[~static]
        num = round(spos.numel() * r)
        if num > 0:
            centers, tok = _cluster_merge(x[s : e + 1, spos].mean(dim=0)[None], num, k, beta, noise[s, spos][None])
            kept.append(spos[centers[0]] + s * n)
            tokens.append(tok[0])
        m = dpos.numel()
        keep = math.ceil(m * r)
        dominant = round(keep * (1 - d))
        feat, score = x[s : e + 1, dpos], attn[s : e + 1, dpos]  # (W, M, D), (W, M)
        top = topk_lowest_index(score, dominant).sort(dim=-1).values  # (W, dominant)
        frame_idx, frame_tok = [dpos[top]], [gather_tokens(feat, top)]
        if keep > dominant:
            rest = torch.ones(w, m, dtype=torch.bool, device=dev).scatter_(1, top, False)
            rest_idx = pos[:m].expand(w, m)[rest].view(w, m - dominant)  # (W, M - dominant) ascending
            rest_pos = dpos[rest_idx]
            centers, tok = _cluster_merge(
                gather_tokens(feat, rest_idx), keep - dominant, k, beta, noise[s : e + 1].gather(1, rest_pos)
            )
            frame_idx.append(rest_pos.gather(1, centers))
            frame_tok.append(tok)
        frames = torch.arange(s, e + 1, device=dev)[:, None] * n
        kept.append((torch.cat(frame_idx, dim=1) + frames).flatten())
        tokens.append(torch.cat(frame_tok, dim=1).reshape(-1, dim))
    return torch.cat(kept), torch.cat(tokens).to(features.dtype)


def holitom_llm_merge(hidden: Tensor, attention: Tensor, r: float = 0.5) -> tuple[Tensor, Tensor]:
    """HoliTom inside the LLM: keep the most attended video tokens, fold the others into them.

    Before decoder layer `HOLITOM_k` (18) in prefill: hidden `(V, D)` = the V video tokens' input
    to that layer, attention `(V,)` = layer `HOLITOM_k - 1`'s head-mean attention of the last
    prompt token to them. Keep `K = round(V (1 - r))` tokens, the top-K attention (descending,
    ties lowest); each other token, in ascending position, joins the kept token of highest
    `cos` (ties, and kept tokens of one direction, i.e. cosine 1 between them: the earlier in that
    top-K order) by `h_t <- (h_t + h_i) / 2`, so a kept token
    with members `i_1 < ... < i_m` ends as `h_t / 2^m + sum_j h_ij / 2^(m - j + 1)`. Returns
    (kept `(K,)` ascending positions, their merged tokens `(K, D)`). Upstream then runs layers
    >= HOLITOM_k on the kept sequence. Budget: `r` is the merged fraction; a keep count maps to
    `r = 1 - keep / V` (HOLITOM_r 0.5 keeps half).

    Differences from upstream `Qwen2Model_holitom.forward`: a zero vector has cosine 0 (upstream
    divides by a zero norm and matches on NaN); ties by position (upstream `topk`); kept tokens of one
    direction share the cosine of the earliest of them, so such a tie goes to it whatever the matrix
    product rounds (upstream's `bmm` may round the equal cosines apart); the halvings are summed in
    closed form; `K = 0` raises (upstream's max over zero kept tokens crashes).
    """
    check_tensor("hidden", hidden, 2, "(V, D)")
    check_tensor("attention", attention, 1, "(V,)")
    if hidden.dim() != 2:
        raise ValueError(f"hidden must have shape (V, D) (exactly 2 dims), got shape {tuple(hidden.shape)}")
    if attention.shape != hidden.shape[:1]:
        raise ValueError(f"attention must have shape (V,) = {tuple(hidden.shape[:1])}, got {tuple(attention.shape)}")
    v = hidden.shape[0]
    r = check_real("r", r, 0.0, 1.0)
    keep = round(v * (1 - r))
    if keep < 1:
        raise ValueError(f"r must keep round(V * (1 - r)) >= 1 of V = {v} tokens, got r = {r}")
    dt = compute_dtype(hidden, attention)
    h = hidden.to(dt)
    top = topk_lowest_index(attention.to(dt), keep)  # (K,) descending attention
    rest = torch.ones(v, dtype=torch.bool, device=h.device).scatter_(0, top, False).nonzero().squeeze(-1)
    unit = normalize(h[top])
    same = unit_cosine(unit, unit) == 1.0  # (K, K) kept tokens of one direction
    same |= torch.eye(keep, dtype=torch.bool, device=h.device)
    first = same.to(torch.uint8).argmax(dim=-1)  # (K,) the earliest slot of each one's direction
    sim = unit_cosine(normalize(h[rest]), unit)[:, first]  # (V - K, K): one direction, one (the earliest) column
    target = sim.argmax(dim=-1)  # (V - K,) slot in `top` order, first maximum
    count = torch.zeros(keep, dtype=torch.long, device=h.device).scatter_add_(0, target, torch.ones_like(target))
    order = torch.sort(target, stable=True).indices  # members grouped by slot, ascending position
    start = torch.cumsum(count, 0) - count
    rank = torch.empty_like(target)
    rank[order] = torch.arange(target.numel(), device=h.device) - start[target[order]]  # 0-based in slot
    weight = torch.exp2(-(count[target] - rank).to(dt))  # 2^-(m - j + 1) with j = rank + 1
    merged = h[top] * torch.exp2(-count.to(dt))[:, None]
    merged.index_add_(0, target, h[rest] * weight[:, None])
    kept, perm = top.sort()
    return kept, merged[perm].to(hidden.dtype)


@register_pruner("holitom")
class HoliTomPruner(MeasuredLLMStage, ClipPruner):
    """HoliTom: its pre-LLM stage on the clip of history frames and the current frame, then its in-LLM merge.

    Pre-LLM, on the projected tokens (upstream: after LLaVA-OneVision's projector): `retain_ratio =
    (k - 0.5) / N`, so an all-dynamic frame keeps exactly `ceil(N r) = k` (`k / N` rounds up to k + 1 for
    some k); static windows raise the others' share, as upstream. The attention each token receives in the
    tower's last layer (`TokenBatch.attention`) stands in for upstream's; density noise is zero. In the LLM
    (after `llm_layer`: upstream's `HOLITOM_k - 1` = 17 in `conf/pruner/holitom.yaml`; None: off):
    `holitom_llm_merge` with `r` on the layer's head-mean attention of the last prompt token and its output;
    the kept tokens keep their positions, earlier layers' caches every token (upstream)."""

    layer_setting = "llm_layer"

    requires = ("attention",)
    projected = True

    def __init__(
        self,
        tau: float = 0.65,
        beta: float = 0.6,
        d: float = 0.0,
        k: int = 7,
        llm_layer: int | None = None,
        r: float = 0.5,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.options = dict(tau=tau, beta=beta, d=d, k=k)
        holitom_select(torch.zeros(1, 1, 1), torch.zeros(1, 1), **self.options)  # checks them, naming a bad one
        self.llm_layers = () if llm_layer is None else (check_int("llm_layer", llm_layer, 0),)
        self.r = check_real("r", r, 0.0, 1.0)

    def clip(self, frames, attention, global_token, k, grid):
        return sort_kept(*holitom_select(frames, attention, (k - 0.5) / frames.shape[1], **self.options))

    def prune_in_llm(self, layer: int, attn: Tensor, hidden: Tensor, visual_index: Tensor) -> LLMPrune:
        last = attn[0, :, -1, visual_index].to(compute_dtype(attn)).mean(dim=0)  # (V,) head mean, last token
        kept, merged = holitom_llm_merge(hidden[0, visual_index], last, self.r)
        self.record(kept.numel())
        return LLMPrune(kept[None], tokens=merged[None])

"""FastVID (Shen et al., 2025), "FastVID: Dynamic Density Pruning for Fast Video Large Language Models"."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from ._common import (
    check_fraction,
    check_int,
    check_tensor,
    compute_dtype,
    gather_tokens,
    normalize,
    snap_,
    topk_lowest_index,
    unit_cosine,
)
from .base import ClipPruner
from .registry import register_pruner

DENSITY_NEIGHBOURS = 4  # the density averages the squared distances to the 4 nearest tokens, self included


def _check_inputs(hidden: object, attention: object, global_features: object, density_noise: object) -> None:
    check_tensor("hidden", hidden, 3, "(T, N, D)")
    if hidden.dim() != 3:
        raise ValueError(f"hidden must have shape (T, N, D) (exactly 3 dims), got shape {tuple(hidden.shape)}")
    t, n, _ = hidden.shape
    check_tensor("attention", attention, 2, "(T, N)")
    if attention.shape != (t, n):
        raise ValueError(f"attention must have shape (T, N) = {(t, n)}, got {tuple(attention.shape)}")
    check_tensor("global_features", global_features, 2, "(T, Dg)")
    if global_features.dim() != 2 or global_features.shape[0] != t:
        raise ValueError(f"global_features must have shape (T, Dg) with T = {t}, got {tuple(global_features.shape)}")
    if density_noise is not None:
        check_tensor("density_noise", density_noise, 2, "(T, N)")
        if density_noise.shape != (t, n):
            raise ValueError(
                f"density_noise must be None or of shape (T, N) = {(t, n)}, got {tuple(density_noise.shape)}"
            )


def _dyseg_lengths(global_features: Tensor, dyseg_c: int, dyseg_tau: float) -> list[int]:
    """DySeg: frame lengths of the segments, in frame order. `s_t = cos(g_t, g_{t+1})` (snapped at 1);
    a segment ends after frame t for the `dyseg_c - 1` smallest `s_t` (ties lowest t) and every `s_t < tau`."""
    g = normalize(global_features)  # (T, Dg)
    sim = snap_((g[:-1] * g[1:]).sum(dim=-1))  # (T - 1,)
    cut = sim < dyseg_tau
    cut[topk_lowest_index(-sim, dyseg_c - 1)] = True
    ends = torch.cat([cut.nonzero().squeeze(-1).cpu(), torch.tensor([g.shape[0] - 1])])
    return torch.diff(ends, prepend=torch.tensor([-1])).tolist()


def _anchor_counts(lengths: list[int], c: int, dtm_p: int, m: int, retention_ratio: float) -> list[int]:
    """Anchors per frame: in a segment of L frames, `(c * L) // ceil(L / p)` on the frames j with
    `(L - 1 - j) % p == 0` (the last frame, then every p-th one before it), 0 elsewhere; at most the
    frame's `m` non-salient tokens (upstream's topk crashes beyond)."""
    counts = []
    for length in lengths:
        per = (c * length) // math.ceil(length / dtm_p)
        if per > m:
            raise ValueError(
                f"retention_ratio={retention_ratio} with dtm_p={dtm_p}: a segment of {length} frames puts {per} "
                f"anchors on one frame, more than its M = {m} non-salient tokens; lower retention_ratio or dtm_p"
            )
        counts += [per if (length - 1 - j) % dtm_p == 0 else 0 for j in range(length)]
    return counts


def _density_score(x: Tensor, noise: Tensor) -> Tensor:
    """DPC-kNN score `delta * rho` of each frame's tokens, x `(F, M, D)`, noise `(F, M)` -> `(F, M)`."""
    dist = torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist") / x.shape[-1] ** 0.5  # (F, M, M), exact
    nearest = dist.topk(DENSITY_NEIGHBOURS, dim=-1, largest=False).values  # (F, M, 4) ascending
    rho = (-(nearest**2).mean(dim=-1)).exp() + noise  # (F, M)
    higher = rho[:, None, :] > rho[:, :, None]  # (F, M, M): [i, j] = rho_j > rho_i
    dist_max = dist.amax(dim=(1, 2), keepdim=True)  # (F, 1, 1)
    delta = torch.where(higher, dist, dist_max).amin(dim=-1)  # (F, M)
    return delta * rho


def _merge(anchors: Tensor, sources: Tensor, dtm_beta: float) -> Tensor:
    """DTM: anchors `(B, k, D)` (ascending index), sources `(B, P, D)` or `(P, D)` -> merged anchors `(B, k, D)`:
    each source joins its argmax-cosine anchor, `a' = w a + (1 - w) mean(joined)`, `w = max(1 / (n + 1), beta)`
    (an anchor joined by none stays as it is). Anchors of one direction (cosine snapped to 1) share the cosine
    column of the lowest of them, since a matrix product may round identical columns differently; so a tie
    goes to the lowest index."""
    unit = normalize(anchors)
    same = unit_cosine(unit, unit) == 1.0  # (B, k, k)
    same |= torch.eye(anchors.shape[1], dtype=torch.bool, device=anchors.device)
    first = same.to(torch.uint8).argmax(dim=-1)  # (B, k) lowest anchor of the same direction
    sim = unit_cosine(normalize(sources), unit)  # (B, P, k)
    sim = sim.gather(-1, first[:, None, :].expand_as(sim))
    onehot = F.one_hot(sim.argmax(dim=-1), anchors.shape[1]).to(anchors.dtype)  # (B, P, k)
    joined = onehot.sum(dim=1).unsqueeze(-1)  # (B, k, 1)
    mean = (onehot.transpose(1, 2) @ sources) / joined.clamp_min(1)  # (B, k, D)
    w = (1 / (joined + 1)).clamp_min(dtm_beta)
    return w * anchors + (1 - w) * mean


def fastvid_select(
    hidden: Tensor,
    attention: Tensor,
    global_features: Tensor,
    retention_ratio: float = 0.10,
    dyseg_c: int = 8,
    dyseg_tau: float = 0.9,
    stprune_d: float = 0.4,
    dtm_p: int = 4,
    dtm_beta: float = 0.6,
    density_noise: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """FastVID's DySeg + STPrune (salient tokens + density-based token merging) on a clip's video tokens.

    hidden `(T, N, D)`: LLM input embeddings of the video tokens; attention `(T, N)`: SigLIP MAP-head
    attention pooled to the token grid; global_features `(T, Dg)`: MAP-head output per frame.
    Returns kept `(K,)` long flat indices `frame * N + token`, ascending, and their tokens `(K, D)`
    (hidden's dtype): salient tokens unchanged, anchors merged.

    - DySeg: `s_t = cos(g_t, g_{t+1})`; a segment ends after frame t for the `dyseg_c - 1` smallest
      `s_t` and for every `s_t < dyseg_tau` (needs `1 <= dyseg_c <= T`).
    - Per frame `R = int(N * retention_ratio)`, `S = R - int(R * stprune_d)` salient tokens (top-S
      attention), `C = R - S`. In a segment of L frames, frame j gets `(C * L) // ceil(L / dtm_p)`
      anchors if `(L - 1 - j) % dtm_p == 0`, else 0.
    - Density on each frame's `M = N - S` non-salient tokens: `dist = ||x_i - x_j|| / sqrt(D)`,
      `rho_i = exp(-mean of the 4 smallest dist_ij^2, j = i included) + noise_i`,
      `delta_i = min_{j: rho_j > rho_i} dist_ij` (none: the frame's max dist); anchors = the
      top-count `delta * rho`.
    - Merging: a frame with count == C merges its own non-salient tokens, a frame with count > C all
      non-salient tokens of its segment; each token joins its argmax-cosine anchor of that frame,
      `anchor' = w anchor + (1 - w) mean(joined)`, `w = max(1 / (n_joined + 1), dtm_beta)`.
      Non-salient tokens of a count-0 frame in a segment without a count > C frame vanish.
    So `K = T * S + sum of the counts <= T * R`. Ties (attention, s_t, score, cosine) go to the lowest
    index; a cosine within 64 ulps of 1 is 1, so duplicated frames give `s_t = 1` exactly; a zero
    vector has cosine 0 with anything.

    Budget: the project's `ratio` (fraction removed) maps to `retention_ratio = 1 - ratio`, so
    `R = int(N * (1 - ratio))`, the project's `keep` (729 per frame: 0.3 / 0.2 / 0.1 -> R = 218 / 145
    / 72); for an explicit `keep` pass `(keep + 0.5) / N` (`keep / N` may round to R = keep - 1).
    density_noise: None (zeros) or `(T, N)` added to the density of token `(t, i)` (salient entries
    unused); upstream adds `torch.rand * 1e-6` over the non-salient tokens in ascending order.

    Differences from upstream (LunarShen/FastVID, LLaVA-OneVision `modeling_qwen2.py`; LightCompress
    is the same code): tie orders are defined (upstream `torch.topk` / `argmax` leave them open, and
    its anchors are in descending-score order, so a cosine tie goes to the higher-score anchor);
    distances are exact (upstream's `torch.cdist` takes the matrix-product path, in float32, whose
    self-distance is not 0); float64 inputs compute in float64; join counts are exact (upstream keeps
    them in the hidden dtype, bf16 in the released models); zero vectors have cosine 0 (upstream
    divides by a zero norm); `C = 0` (e.g. R = 1 with stprune_d < 1) keeps the salient tokens only
    (upstream's argmax over zero anchors crashes). ValueError where upstream crashes: `T < dyseg_c`,
    `R < 1`, `M < 4` with `C > 0`, more anchors on a frame than its M tokens. The noise is an input.
    """
    _check_inputs(hidden, attention, global_features, density_noise)
    t, n, d = hidden.shape
    retention_ratio = check_fraction("retention_ratio", retention_ratio, low_open=True)
    dyseg_c = check_int("dyseg_c", dyseg_c, 1, t)
    if isinstance(dyseg_tau, bool) or not isinstance(dyseg_tau, (int, float)) or not math.isfinite(dyseg_tau):
        raise ValueError(f"dyseg_tau must be a finite real number (a cosine threshold), got {dyseg_tau!r}")
    stprune_d = check_fraction("stprune_d", stprune_d)
    dtm_p = check_int("dtm_p", dtm_p, 1)
    dtm_beta = check_fraction("dtm_beta", dtm_beta)
    r = int(n * retention_ratio)
    if r < 1:
        raise ValueError(
            f"retention_ratio must be >= 1 / N = {1 / n:.6g} so that R = int(N * retention_ratio) >= 1, "
            f"got {retention_ratio}"
        )
    s = r - int(r * stprune_d)
    c, m = r - s, n - s
    if c > 0 and m < DENSITY_NEIGHBOURS:
        raise ValueError(
            f"retention_ratio={retention_ratio} with stprune_d={stprune_d} leaves M = N - S = {m} non-salient tokens per "
            f"frame; the density needs M >= {DENSITY_NEIGHBOURS}: lower retention_ratio or raise stprune_d"
        )
    dt = compute_dtype(hidden, attention, global_features)
    dev = hidden.device
    lengths = _dyseg_lengths(global_features.to(dt), dyseg_c, float(dyseg_tau))
    salient = topk_lowest_index(attention.to(dt), s)  # (T, S)
    base = torch.arange(t, device=dev)[:, None] * n  # (T, 1)
    kept, tokens = [(salient + base).reshape(-1)], [gather_tokens(hidden, salient).reshape(-1, d)]
    if c > 0:
        counts = _anchor_counts(lengths, c, dtm_p, m, retention_ratio)
        rest_mask = torch.ones(t, n, dtype=torch.bool, device=dev).scatter_(1, salient, False)
        rest = torch.arange(n, device=dev).expand(t, n)[rest_mask].view(t, m)  # (T, M) ascending
        x = gather_tokens(hidden.to(dt), rest)  # (T, M, D)
        if density_noise is None:
            noise = torch.zeros(t, m, dtype=dt, device=dev)
        else:
            noise = density_noise.to(dt).gather(1, rest)  # (T, M)
        score = _density_score(x, noise)  # (T, M)
        frame_counts = torch.tensor(counts, device=dev)
        own = (frame_counts == c).nonzero().squeeze(-1)  # frames merging their own tokens
        groups = [(own, c, x[own])]
        start = 0
        for length in lengths:
            frames = start + (frame_counts[start : start + length] > c).nonzero().squeeze(-1)
            if frames.numel():  # frames merging the whole segment
                groups.append((frames, counts[start + length - 1], x[start : start + length].reshape(-1, d)))
            start += length
        for frames, k, sources in groups:
            if frames.numel():
                anchors = topk_lowest_index(score[frames], k).sort(dim=-1).values  # (F, k) ascending
                merged = _merge(gather_tokens(x[frames], anchors), sources, dtm_beta)  # (F, k, D)
                kept.append((rest[frames].gather(1, anchors) + base[frames]).reshape(-1))
                tokens.append(merged.reshape(-1, d).to(hidden.dtype))
    kept_all = torch.cat(kept)
    order = kept_all.argsort()
    return kept_all[order], torch.cat(tokens)[order]


@register_pruner("fastvid")
class FastVIDPruner(ClipPruner):
    """FastVID on the clip of history frames and the current frame, on projected tokens (upstream: the
    LLM input embeddings). Proxies for the SigLIP MAP head our towers lack: the attention each token
    receives in the tower's last layer (`TokenBatch.attention`) for the head's attention map, the
    frame's global token (mean patch) for its pooled output. `retention_ratio = (k + 0.5) / N`, so
    `R = k` per frame; `dyseg_c` is capped at the clip's frame count (upstream raises)."""

    requires = ("attention",)
    projected = True

    def __init__(
        self,
        dyseg_c: int = 8,
        dyseg_tau: float = 0.9,
        stprune_d: float = 0.4,
        dtm_p: int = 4,
        dtm_beta: float = 0.6,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.dyseg_c = check_int("dyseg_c", dyseg_c, 1)
        self.options = dict(dyseg_tau=dyseg_tau, stprune_d=stprune_d, dtm_p=dtm_p, dtm_beta=dtm_beta)
        fastvid_select(
            torch.zeros(1, 2, 1), torch.zeros(1, 2), torch.zeros(1, 1), 0.5, 1, **self.options
        )  # checks them

    def clip(self, frames, attention, global_token, k, grid):
        f, n, _ = frames.shape
        return fastvid_select(frames, attention, global_token, (k + 0.5) / n, min(self.dyseg_c, f), **self.options)

"""PruneVid (Huang et al., ACL Findings 2025): temporal segments, static/dynamic token merging, in-LLM pruning."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._common import check_int, check_real, check_tensor, compute_dtype, normalize, snap_, topk_lowest_index
from .base import ClipPruner, MeasuredLLMStage
from .registry import register_pruner
from .types import LLMPrune

MIN_CLUSTER_TOKENS = 15  # upstream clusters a token set only when it holds more than 14 tokens


def _check_noise(name: str, noise: object, shape: tuple[int, ...], dt: torch.dtype, device: torch.device) -> Tensor:
    if noise is None:
        return torch.zeros(shape, dtype=dt, device=device)
    check_tensor(name, noise, len(shape), str(shape))
    if tuple(noise.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(noise.shape)}")
    return noise.to(device=device, dtype=dt)


def _dpc_centers(x: Tensor, num: int, k: int, noise: Tensor) -> tuple[Tensor, Tensor]:
    """DPC-KNN centers (shared with HoliTom): x `(B, M, C)`, density noise `(B, M)` -> (centers
    `(B, num)` in descending `delta * rho` order, ties lowest; distances `(B, M, M)`)."""
    dist = torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist") / math.sqrt(x.shape[-1])  # (B, M, M)
    nearest = torch.topk(dist, k, dim=-1, largest=False).values  # (B, M, k) ascending, self included
    density = torch.exp(-(nearest**2).mean(dim=-1)) + noise  # (B, M)
    higher = density[:, None, :] > density[:, :, None]  # (B, M, M): j denser than i
    dist_max = dist.flatten(1).amax(dim=-1)[:, None, None]
    delta = torch.where(higher, dist, dist_max).amin(dim=-1)  # (B, M)
    return topk_lowest_index(delta * density, num), dist


def _dpc_knn(x: Tensor, num: int, k: int, noise: Tensor) -> tuple[Tensor, Tensor]:
    """DPC-KNN clustering -> (centers `(B, num)`, assignment `(B, M)` of each token to a center
    slot: the nearest center, ties to the earlier slot; a center to its own slot)."""
    centers, dist = _dpc_centers(x, num, k, noise)
    to_center = torch.gather(dist, 1, centers[:, :, None].expand(-1, -1, dist.shape[-1]))  # (B, num, M)
    assign = to_center.argmin(dim=1)  # (B, M): first minimum -> earliest center
    slots = torch.arange(num, device=x.device).expand_as(centers)
    assign.scatter_(1, centers, slots)
    return centers, assign


def _cluster_means(x: Tensor, assign: Tensor, num: int) -> Tensor:
    """Mean of the tokens of each slot: x `(B, M, C)`, assign `(B, M)` -> `(B, num, C)`."""
    b, _, c = x.shape
    sums = torch.zeros(b, num, c, dtype=x.dtype, device=x.device).scatter_add_(1, assign[:, :, None].expand_as(x), x)
    counts = torch.zeros(b, num, dtype=x.dtype, device=x.device).scatter_add_(
        1, assign, torch.ones_like(assign, dtype=x.dtype)
    )
    return sums / counts[:, :, None]


def _refine_labels(labels: list[int]) -> list[int]:
    """Upstream `refine_clusters` on one sequence of frame labels.

    Of each label only its longest runs (all runs of the maximal length) survive, none if that
    length is 1; the other frames become gaps. Left to right, each gap takes the label of the
    longer neighbouring run (left on a tie, left as already relabelled), 0 with no neighbour.
    """
    t = len(labels)
    runs: dict[int, list[tuple[int, int]]] = {}
    start = 0
    for i in range(1, t + 1):
        if i == t or labels[i] != labels[start]:
            runs.setdefault(labels[start], []).append((start, i))
            start = i
    out = list(labels)
    for spans in runs.values():
        longest = max(e - s for s, e in spans)
        for s, e in spans:
            if longest == 1 or e - s < longest:
                out[s:e] = [-1] * (e - s)
    i = 0
    while i < t:
        if out[i] != -1:
            i += 1
            continue
        s = i
        while i < t and out[i] == -1:
            i += 1
        left = right = None
        left_len = right_len = 0
        if s > 0:
            left = out[s - 1]
            j = s - 1
            while j >= 0 and out[j] == left:
                j -= 1
            left_len = s - 1 - j
        if i < t:
            right = out[i]
            j = i
            while j < t and out[j] == right:
                j += 1
            right_len = j - i
        if right_len > left_len or left is None:
            label = right if right is not None else 0
        else:
            label = left
        out[s:i] = [label] * (i - s)
    return out


def _segments(labels: list[int]) -> list[int]:
    """Lengths of the runs of equal labels."""
    lengths, start = [], 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            lengths.append(i - start)
            start = i
    return lengths


def _merge(x: Tensor, pos: Tensor, cluster_ratio: float, k: int, noise: Tensor) -> tuple[Tensor, Tensor]:
    """Token sets x `(B, M, C)` at positions pos `(B, M)` -> DPC cluster means with their centers'
    positions when M > 14, else unchanged."""
    m = x.shape[1]
    if m < MIN_CLUSTER_TOKENS:
        return pos, x
    num = int(m * cluster_ratio)
    centers, assign = _dpc_knn(x, num, k, noise)
    return torch.gather(pos, 1, centers), _cluster_means(x, assign, num)


def prunevid_select(
    features: Tensor,
    temporal_segment_ratio: float = 0.25,
    tau: float = 0.8,
    cluster_ratio: float = 0.5,
    k: int = 7,
    temporal_noise: Tensor | None = None,
    spatial_noise: Tensor | None = None,
    spatial_k: int | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """PruneVid before the LLM: temporal segmentation, static/dynamic split, DPC-KNN merging.

    DPC-KNN on tokens x `(M, C)` with `c` clusters: `d_ij = |x_i - x_j| / sqrt(C)`, density
    `rho_i = exp(-mean of the k smallest d_ij^2, self included) + noise_i`, `delta_i = min d_ij`
    over `rho_j > rho_i` (else the call's max d), centers = the `c` largest `delta * rho`
    (descending, ties lowest); every token joins its nearest center (ties to the earlier center),
    a center its own; a cluster becomes the mean of its tokens, in center order.
    1. Segments: DPC-KNN on the frame means `mean_i f_ti` with `int(T * temporal_segment_ratio)`
       clusters; upstream `refine_clusters` (`_refine_labels`); segments = runs of equal labels.
    2. Per segment of W frames starting at frame s: `sim_i = (sum_{w, t} cos(f_wi, f_ti) - W) /
       (W (W - 1))` (W = 1: no static token); static positions = `sim_i > tau` ascending, a static
       token = the mean over the W frames; dynamic tokens = the other positions of each frame.
    3. Each set of more than 14 tokens (the static set; each frame's dynamic set) is merged by
       DPC-KNN into `int(M * cluster_ratio)` clusters, smaller sets are kept as they are.
    Output, in upstream order: per segment its static tokens, then each frame's dynamic tokens.
    features `(T, N, D)` -> (kept `(K,)` long flat indices `frame * N + token`: a cluster is
    reported at its center, a static token at frame s; tokens `(K, D)`; segments `(S, 3)` long
    rows (frames W, static count, dynamic count over the W frames), the input of
    `prunevid_llm_select`). `temporal_noise (T,)` and `spatial_noise (T, N)` are upstream's density
    noise (`torch.rand * 1e-6` per call; None = zeros): the static set of a segment uses row s, a
    frame's dynamic set its own row. Budget: adaptive, no count (all dynamic: int(N *
    cluster_ratio) per frame). Needs T >= k (upstream's temporal top-k crashes), k <= 15.
    `spatial_k` (None: k) is the DPC-KNN k of the token sets alone (upstream hard-codes 7 there and
    passes its k = 7 to the temporal step; a clip shorter than 7 frames needs a smaller temporal k).

    Differences from upstream `merge_frames_dynamic` (Visual-AI/PruneVid; LightCompress
    `prunevid.py`): float64 in, float64 distances (upstream casts to float32); exact pairwise
    distances (upstream's `cdist` uses the matrix-product form, inexact near 0); ties by index
    (upstream `topk`); cosines snapped at 1 and zero vectors with cosine 0 (the `- W` self term is
    kept, so a zero token's `sim` is lower); W = 1 gives no static token (upstream divides by
    W - 1 = 0: +-inf or NaN by rounding, so most tokens would count as static; its segments never
    have one frame, as it needs T >= 2 and refines segments to at least 2 frames); invalid ratios
    raise ValueError instead of crashing in `topk` / `argmin`.
    """
    check_tensor("features", features, 3, "(T, N, D)")
    if features.dim() != 3:
        raise ValueError(f"features must have shape (T, N, D) (exactly 3 dims), got shape {tuple(features.shape)}")
    t, n, d = features.shape
    temporal_segment_ratio = check_real("temporal_segment_ratio", temporal_segment_ratio, 0.0, 1.0, low_open=True)
    n_seg = int(t * temporal_segment_ratio)
    if n_seg < 1:
        raise ValueError(
            f"temporal_segment_ratio must give int(T * ratio) >= 1 temporal clusters, got {temporal_segment_ratio} with T = {t}"
        )
    tau = check_real("tau", tau, -1.0, 1.0)
    cluster_ratio = check_real("cluster_ratio", cluster_ratio, 1.0 / MIN_CLUSTER_TOKENS, 1.0)
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= min(t, MIN_CLUSTER_TOKENS):
        raise ValueError(f"k must be an int in [1, {min(t, MIN_CLUSTER_TOKENS)}] (T = {t}, upstream uses 7), got {k!r}")
    spatial_k = k if spatial_k is None else spatial_k
    if isinstance(spatial_k, bool) or not isinstance(spatial_k, int) or not 1 <= spatial_k <= MIN_CLUSTER_TOKENS:
        raise ValueError(
            f"spatial_k must be an int in [1, {MIN_CLUSTER_TOKENS}] or None (upstream 7), got {spatial_k!r}"
        )
    dt, dev = compute_dtype(features), features.device
    x = features.to(dt)  # (T, N, D)
    t_noise = _check_noise("temporal_noise", temporal_noise, (t,), dt, dev)
    s_noise = _check_noise("spatial_noise", spatial_noise, (t, n), dt, dev)
    _, frame_label = _dpc_knn(x.mean(dim=1)[None], n_seg, k, t_noise[None])
    lengths = _segments(_refine_labels(frame_label[0].tolist()))
    normed = normalize(x)
    kept, tokens, rows = [], [], []
    start = 0
    for w in lengths:
        seg = x[start : start + w]  # (W, N, D)
        if w > 1:
            cos = snap_(torch.einsum("wnd,vnd->nwv", normed[start : start + w], normed[start : start + w]))  # (N, W, W)
            static = (cos.sum(dim=(-2, -1)) - w) / (w * (w - 1)) > tau  # (N,)
        else:
            static = torch.zeros(n, dtype=torch.bool, device=dev)
        pos = torch.arange(n, device=dev)
        spos, dpos = pos[static], pos[~static]
        idx, tok = _merge(
            seg[:, spos].mean(dim=0)[None], spos[None], cluster_ratio, spatial_k, s_noise[start, spos][None]
        )
        kept.append(idx[0] + start * n)
        tokens.append(tok[0])
        frames = torch.arange(start, start + w, device=dev)[:, None]
        idx, tok = _merge(seg[:, dpos], dpos.expand(w, -1), cluster_ratio, spatial_k, s_noise[start : start + w, dpos])
        kept.append((idx + frames * n).flatten())
        tokens.append(tok.reshape(-1, d))
        rows.append((w, kept[-2].numel(), kept[-1].numel()))
        start += w
    segments = torch.tensor(rows, dtype=torch.long, device=dev)
    return torch.cat(kept), torch.cat(tokens).to(features.dtype), segments


def prunevid_llm_select(attention: Tensor, segments: Tensor, alpha: float = 0.4) -> Tensor:
    """PruneVid inside the LLM: keep the most attended video tokens of each segment part.

    attention `(H, Q, V)`: at layer `selected_layer` (10) during prefill, the attention of the Q
    text tokens after the video to the V video tokens (laid out as `prunevid_select` returns them),
    which upstream computes as `softmax(q k^T / sqrt(d))` over the whole sequence from pre-RoPE
    queries and keys and **without the causal mask**. `a_v = max_h max_q attention`. For each row
    `(W, S, Dyn)` of `segments`: the top `int(S * alpha)` static tokens, and of each of the W
    frames' `Dyn / W` dynamic tokens the top `int(Dyn / W * alpha)` (ties lowest position).
    Returns the kept positions in `[0, V)`, ascending (upstream sorts them). Upstream then cuts the
    hidden states after that layer and the KV cache of layers 0..selected_layer to these tokens.
    Budget: `alpha` (0.4) is a per-part fraction, no count.

    Differences from upstream `VTPWindowCache.process_attention`: ties by position (upstream `topk`).
    LightCompress has no in-LLM stage (its config's `selected_layers` / `alphas` are not read).
    """
    check_tensor("attention", attention, 3, "(H, Q, V)")
    if attention.dim() != 3:
        raise ValueError(f"attention must have shape (H, Q, V) (exactly 3 dims), got shape {tuple(attention.shape)}")
    v = attention.shape[-1]
    bad_type = not isinstance(segments, Tensor) or segments.is_floating_point() or segments.dtype == torch.bool
    if bad_type or segments.dim() != 2 or segments.shape[-1] != 3:
        shape = tuple(segments.shape) if isinstance(segments, Tensor) else type(segments).__name__
        raise ValueError(f"segments must be an integer tensor of shape (S, 3) (frames, static, dynamic), got {shape}")
    rows = segments.tolist()
    if sum(s + dyn for _, s, dyn in rows) != v or any(w < 1 or s < 0 or dyn < 0 or dyn % w for w, s, dyn in rows):
        raise ValueError(
            f"segments must hold rows (W >= 1, static >= 0, dynamic divisible by W) whose static + dynamic "
            f"sum to V = {v}, got {rows}"
        )
    alpha = check_real("alpha", alpha, 0.0, 1.0)
    score = attention.to(compute_dtype(attention)).amax(dim=(0, 1))  # (V,)
    kept, start = [], 0
    for w, s, dyn in rows:
        kept.append(topk_lowest_index(score[start : start + s], int(s * alpha)) + start)
        per = dyn // w
        part = score[start + s : start + s + dyn].view(w, per)  # (W, Dyn / W)
        top = topk_lowest_index(part, int(per * alpha))  # (W, k)
        offset = start + s + per * torch.arange(w, device=score.device)[:, None]
        kept.append((top + offset).flatten())
        start += s + dyn
    return torch.cat(kept).sort().values


@register_pruner("prunevid")
class PruneVidPruner(MeasuredLLMStage, ClipPruner):
    """PruneVid: its pre-LLM stage on the clip of history frames and the current frame, then its in-LLM stage.

    Pre-LLM, on the projected tokens (upstream: after PLLaVA's projector): `cluster_ratio = max((k + 0.5) / N,
    1 / 15)` (an all-dynamic frame keeps `int(N * cluster_ratio)` = the per-frame budget, where `k / N` rounds
    down to k - 1 for some k; below 1/15 upstream's 15-token sets get no cluster), static merging removes
    more. For short clips (one frame; most calls of a StreamVLN window) the temporal cluster count is
    at least 1 and the temporal DPC-KNN `k` at most the frame count (upstream raises); the token sets'
    DPC-KNN keeps `k`. Density noise is zero.
    In the LLM (after `llm_layer`: upstream's `selected_layer` 10 in `conf/pruner/prunevid.yaml`; None: off):
    `prunevid_llm_select` with `alpha` on that layer's unmasked pre-RoPE attention of the text after the
    visual tokens, the pre-LLM stage's segments mapping the LLM's visual tokens (ascending flat order) to
    upstream's layout; the layer's output and the cache entries of layers 0..`llm_layer` keep the selected tokens, at their positions (upstream)."""

    layer_setting = "llm_layer"

    attention_from = "unmasked"
    projected = True

    def __init__(
        self,
        temporal_segment_ratio: float = 0.25,
        tau: float = 0.8,
        k: int = 7,
        llm_layer: int | None = None,
        alpha: float = 0.4,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.temporal_segment_ratio = check_real("temporal_segment_ratio", temporal_segment_ratio, 0.0, 1.0, True)
        self.tau = check_real("tau", tau, -1.0, 1.0)
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 15:
            raise ValueError(f"k must be an int in [1, 15], got {k!r}")
        self.k = k
        self.llm_layers = () if llm_layer is None else (check_int("llm_layer", llm_layer, 0),)
        self.alpha = check_real("alpha", alpha, 0.0, 1.0)
        self.layout: tuple[Tensor, Tensor] | None = None  # the last clip's upstream order and segments

    def clip(self, frames, attention, global_token, k, grid):
        f, n, _ = frames.shape
        ratio = self.temporal_segment_ratio if int(f * self.temporal_segment_ratio) >= 1 else 1.0
        kept, tokens, segments = prunevid_select(
            frames, ratio, self.tau, min(1.0, max((k + 0.5) / n, 1 / 15)), min(self.k, f), spatial_k=self.k
        )
        kept, order = kept.sort()  # order[p]: the upstream place of the p-th kept token
        self.layout = (order, segments)
        return kept, tokens[order]

    def cropped_layers(self, layer: int) -> tuple[int, ...]:
        return tuple(range(layer + 1))

    def prune_in_llm(self, layer: int, attn: Tensor, hidden: Tensor, visual_index: Tensor) -> LLMPrune:
        v = visual_index.numel()
        if self.layout is None or self.layout[0].numel() != v:
            got = None if self.layout is None else self.layout[0].numel()
            raise ValueError(
                f"prunevid's in-LLM stage needs its pre-LLM selection of this call's {v} visual tokens (it has {got}); "
                "call select on the clip first, with B = 1"
            )
        order, segments = self.layout
        self.layout = None
        att = attn[0][..., visual_index]  # (H, T, V) in the LLM's order
        upstream = torch.empty_like(att)
        upstream[..., order] = att
        rank = torch.empty_like(order)
        rank[order] = torch.arange(v, device=order.device)  # upstream place -> the LLM's
        keep = rank[prunevid_llm_select(upstream, segments, self.alpha)].sort().values
        self.record(keep.numel())
        return LLMPrune(keep[None])

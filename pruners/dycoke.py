"""DyCoke (Tao et al., CVPR 2025): temporal token merging across frames plus dynamic KV-cache pruning."""

from __future__ import annotations

import torch
from torch import Tensor

from ._common import check_fraction, check_tensor, compute_dtype, normalize, snap_, topk_lowest_index
from .base import ClipPruner
from .registry import register_pruner

MIN_FRAMES = 5  # upstream's second pass stacks an empty list below this


def _check_count(name: str, value: object, n: int) -> int:
    """Check that a kept count is an int in [0, n] (0 is legal: upstream's `topk(0)` keeps nothing)."""
    if isinstance(value, Tensor) and value.numel() == 1 and not value.is_floating_point() and value.dtype != torch.bool:
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= n:
        raise ValueError(f"{name} must be an int in [0, {n}] (the number of tokens), got {value!r}")
    return value


def _ttm_schedule(num_frames: int) -> tuple[list[int], list[int]]:
    """Upstream's pruned frames and, for each, the frame it is compared with: pass 1 prunes i + 1
    against i for i = 0, 2, ...; pass 2 prunes i + 2 against i for i in range(0, T - 4, 4)."""
    pairs = [(i + 1, i) for i in range(0, num_frames - 1, 2)] + [(i + 2, i) for i in range(0, num_frames - 4, 4)]
    return [p for p, _ in pairs], [r for _, r in pairs]


def dycoke_ttm(features: Tensor, merging_ratio: float = 0.7, keep: int | None = None) -> Tensor:
    """DyCoke stage 1 (temporal token merging): which tokens of a clip survive, as flat indices.

    A pruned frame f with reference frame g keeps its `keep` tokens with the lowest
    `c_i = cos(f_i, g_i)` (same position i), in ascending-cosine order, ties to the lowest index;
    `keep = int((1 - merging_ratio) * N)` (729 tokens: 0.7 / 0.8 / 0.9 -> 218 / 145 / 72), or
    `keep` when given, in [0, N]. Pass 1 prunes frame i + 1 against frame i for i = 0, 2, ...;
    pass 2 prunes frame i + 2 against frame i for `i in range(0, T - 4, 4)`. features `(T, N, D)`
    -> `(K,)` long indices `frame * N + token`, frames in order, an unpruned frame as `0..N-1`.

    Upstream quirks kept (`dycole_ttm`, KD-TAO/DyCoke): with odd T the last frame is dropped; with
    T = 8 pass 2 prunes only frame 2 (not 6). As upstream, `keep = 0` (merging_ratio 1) drops the
    pruned frames entirely. Differences: T < 5 raises ValueError (upstream crashes stacking an
    empty list); upstream breaks ties by `torch.topk`'s unspecified order; upstream's norm clamps
    (1e-12, 1e-8) shrink the cosine of a non-zero token with a tinier norm (a zero token has
    cosine 0 in both); cosines within 64 ulps of 1 count as 1, so duplicated frames tie exactly.
    """
    check_tensor("features", features, 3, "(T, N, D)")
    if features.dim() != 3:
        raise ValueError(f"features must have shape (T, N, D) (exactly 3 dims), got shape {tuple(features.shape)}")
    t, n, _ = features.shape
    if t < MIN_FRAMES:
        raise ValueError(f"features must have T >= {MIN_FRAMES} frames (upstream crashes below that), got T = {t}")
    merging_ratio = check_fraction("merging_ratio", merging_ratio)
    keep = int((1 - merging_ratio) * n) if keep is None else _check_count("keep", keep, n)
    pruned, refs = _ttm_schedule(t)
    normed = normalize(features.to(compute_dtype(features)))  # (T, N, D)
    cos = snap_((normed[pruned] * normed[refs]).sum(dim=-1))  # (P, N)
    kept = torch.sort(cos, dim=-1, stable=True).indices[:, :keep]  # (P, keep) ascending cosine
    tokens = [torch.arange(n, device=features.device)] * (t - t % 2)
    for row, frame in enumerate(pruned):
        tokens[frame] = kept[row]
    return torch.cat([frame * n + idx for frame, idx in enumerate(tokens)])


def dycoke_kv_select(
    attention: Tensor, previous: Tensor | None = None, ratio: float = 0.8, threshold: float = 0.9
) -> Tensor | None:
    """DyCoke stage 2 (dynamic KV-cache pruning) at one decode step: which visual KV entries to keep.

    `attention (V,)`: head-mean attention of the last query to the V visual keys; `previous (V,)`:
    the same at the previous decode step (None at the first). If `previous` is given and
    `cos(attention, previous) >= threshold` returns None (keep the previous selection).
    Otherwise returns the `int(V * (1 - ratio))` highest-attention positions, ascending (upstream
    `topk(sorted=False)`, a set), ties to the lowest index; the count may be 0 (ratio 1), as upstream.

    Differences from upstream `dycoke_pruning` / `update_cache` (KD-TAO/DyCoke): the threshold is an
    argument (upstream hard-codes 0.9); with `previous=None` the top-k is always returned (upstream
    scores that case as similarity 0, so it skips the update when threshold <= 0); tie order is
    defined; a cosine within 64 ulps of 1 counts as 1 (identical attention always reuses the
    selection); norms below 1e-8 are not clamped (upstream `F.cosine_similarity` clamps them).
    Upstream clears its selection below layer `dycoke_l` at every decode step, so there a
    similarity >= 0.9 makes that step attend to the full cache, not to the previous selection; and
    its attention is that of layer `dycoke_l - 1`, read before layer `dycoke_l` runs. Positions are
    relative to the first visual key; the caller adds its offset.
    """
    check_tensor("attention", attention, 1, "(V,)")
    if attention.dim() != 1:
        raise ValueError(f"attention must have shape (V,) (exactly 1 dim), got shape {tuple(attention.shape)}")
    ratio = check_fraction("ratio", ratio)
    threshold = check_fraction("threshold", threshold)
    if previous is not None:
        check_tensor("previous", previous, 1, "(V,)")
        if previous.shape != attention.shape:
            raise ValueError(
                f"previous must have the shape of attention {tuple(attention.shape)}, got {tuple(previous.shape)}"
            )
        dt = compute_dtype(attention, previous)
        similarity = snap_(normalize(attention.to(dt)) @ normalize(previous.to(dt)))  # ()
        if float(similarity) >= threshold:
            return None
    v = attention.shape[0]
    keep = int(v * (1 - ratio))
    return topk_lowest_index(attention.to(compute_dtype(attention)), keep).sort().values


@register_pruner("dycoke")
class DyCokePruner(ClipPruner):
    """DyCoke on the clip of history frames and the current frame: temporal token merging (stage 1) before the
    LLM, and dynamic KV-cache pruning (stage 2) at every decode step.

    Stage 1: `dycoke_ttm` with its per-pruned-frame `keep` = the per-frame budget; the frames it does not prune
    keep all N tokens, so DyCoke keeps more than the budget (the tables' kept counts say so). Differences from
    upstream, for an agent: a clip of fewer than 5 frames (upstream crashes) keeps every token; in an odd clip
    upstream drops the last frame, which is the current view here, so it keeps that frame whole.
    Stage 2 (`kv_prune`): before decoder layer `kv_layer` (upstream `dycoke_l` = 3) of each decode step,
    `dycoke_kv_select` on layer `kv_layer - 1`'s head-mean attention of the step's query to the last prefill's
    visual keys (against the previous step's); layers `kv_layer`.. then attend to the selected `int(V (1 -
    kv_ratio))` visual keys, or, when the attention is as before (cosine >= `kv_threshold`), to all of them,
    as upstream clears its selection then. The KV cache keeps every entry."""

    def __init__(
        self, kv_prune: bool = True, kv_layer: int = 3, kv_ratio: float = 0.8, kv_threshold: float = 0.9, **kwargs
    ):
        super().__init__(**kwargs)
        if isinstance(kv_layer, bool) or not isinstance(kv_layer, int) or kv_layer < 1:
            raise ValueError(
                f"kv_layer must be an int >= 1 (a layer after the one whose attention it reads), got {kv_layer!r}"
            )
        self.kv_ratio = check_fraction("kv_ratio", kv_ratio)
        self.kv_threshold = check_fraction("kv_threshold", kv_threshold)
        self.decode_layer = kv_layer if kv_prune else None
        self._previous: Tensor | None = None

    def clip(self, frames, attention, global_token, k, grid):
        f, n, _ = frames.shape
        if f < MIN_FRAMES:
            return torch.arange(f * n, device=frames.device), None
        kept = dycoke_ttm(frames, keep=k)
        if f % 2:
            kept = torch.cat([kept, torch.arange((f - 1) * n, f * n, device=frames.device)])
        return kept.sort().values, None

    def start_decode(self) -> None:
        self._previous = None

    def decode_select(self, attention: Tensor) -> Tensor | None:
        kept = dycoke_kv_select(attention, self._previous, self.kv_ratio, self.kv_threshold)
        self._previous = attention
        return kept

"""CDPruner (Zhang et al., NeurIPS 2025): visual token pruning by conditional DPP, fast greedy MAP inference."""

from __future__ import annotations

import torch
from torch import Tensor

from ._common import (
    check_features_and_scores,
    check_k,
    check_same_lead,
    check_tensor,
    compute_dtype,
    cosine,
    normalize,
)
from ._greedy import _rows
from .base import FramePruner
from .registry import register_pruner

_OFFSET = 1e-6  # upstream's offset in the relevance min-max normalisation
_TIE_ULPS = 64  # gains this many ulps of the largest diag(L) apart count as tied (as `_common.snap_`)
_KERNEL_MAX_ELEMENTS = 2**25  # B * N * N above this: never build the kernel (128 MiB in float32)
_GEMM_SPEEDUP = 4  # a matrix product's throughput over a matrix-vector product's, for the path choice


def cdpruner_relevance(image_embeds: Tensor, text_embeds: Tensor) -> Tensor:
    """Instruction relevance of each visual token, normalised per sample (the DPP's quality term).

    `r_i = -mean_m cos(image_embeds_i, text_embeds_m)` (the minus sign as upstream), then
    `r = (r - min r + 1e-6) / (max r - min r)` with min and max over the sample's N tokens.
    image_embeds `(..., N, C)`, text_embeds `(..., M, C)` -> `(..., N)`, in float32 (float64 for
    float64 inputs). A zero vector has cosine 0 with everything. Differences from upstream: min and
    max per sample (upstream: over the whole batch); text embeddings per sample (upstream: one
    `(M, C)` for the batch); constant relevance (`max r = min r`) gives `r = 1` (upstream divides by
    zero); zero vectors give no NaN.
    """
    _check_embeds(image_embeds, text_embeds)
    dt = compute_dtype(image_embeds, text_embeds)
    return _relevance(image_embeds.to(dt), text_embeds.to(dt))


def cdpruner_dpp_select(features: Tensor, relevance: Tensor, k: int) -> Tensor:
    """Greedy MAP inference (Chen et al., NeurIPS 2018) of the DPP with kernel `L = diag(r) S diag(r)`.

    `S = cos(features)` (`S_ii = 1`; a zero vector has cosine 0 with everything), `r = relevance`
    (>= 0; any positive multiple of it picks the same). `d2 = diag(L)`; repeat k times:
    `j = argmax d2` over the unpicked tokens with positive gain, `e = (L[j] - sum_t c_t[j] c_t) /
    sqrt(d2[j])`, append `e` to the `c_t`, `d2 -= e^2`, mark j picked. features `(..., N, D)`,
    relevance `(..., N)`, k a count in [1, N] -> `(..., k)` long indices in pick order. Computed in
    float32 (float64 for float64 inputs).

    Ties: every argmax takes the lowest index among the candidates within `64 * eps * max diag(L)`
    of the maximum, so gains equal up to rounding (an exact duplicate's) go to the lowest index.
    Rank: a gain counts as positive when `d2_j > sqrt(eps) * L_jj` (token j's unit feature is
    farther from the span of the picked ones than rounding; Chen et al. stop at `d2 < eps`). Once
    no unpicked token has one (more picks than the kernel's rank: duplicates, zero vectors, k near
    N), the remaining picks are the unpicked tokens by descending `L_jj = r_j^2` (0 for a zero
    vector), ties as above; no NaN arises and no token repeats.

    The update runs on the built N x N kernel only when a flop count says that is cheaper (and
    `B N^2 <= 2^25`); otherwise on S's factors: with `b_i = r_i f_i / |f_i|`, `L = B B^T` and
    `e = B u / |u|`, `u` the residual of `b_j` against the earlier picks' unit directions
    (Gram-Schmidt, twice; `|u|^2` is `d2[j]` without the running subtractions' rounding), so a step
    costs one `(N, D)` matrix-vector product and memory stays `O(N D + k D)`.

    Differences from upstream (`llava/model/llava_arch.py`): the result is in pick order (upstream
    sorts it); beyond the kernel's rank upstream divides by `sqrt(<= 0)` and picks among NaNs
    (possibly a token twice); ties within rounding go to the lowest index (upstream: exact
    `argmax`); zero vectors give no NaN; `S_ii = 1` exactly; float64 inputs compute in float64.
    """
    check_features_and_scores(features, relevance, "relevance")
    n, d = features.shape[-2:]
    k = check_k(k, n)
    if bool((relevance < 0).any()):
        raise ValueError(f"relevance must be >= 0 everywhere, got min {float(relevance.min())}")
    dt = compute_dtype(features, relevance)
    lead = features.shape[:-2]
    unit = normalize(features.to(dt)).reshape(-1, n, d)
    picks = _dpp_greedy(unit, relevance.to(dt).reshape(-1, n), k)
    return picks.reshape(*lead, k)


def cdpruner_select(features: Tensor, image_embeds: Tensor, text_embeds: Tensor, k: int) -> Tensor:
    """CDPruner's selection: the conditional DPP's greedy MAP picks, relevance from CLIP embeddings.

    `S = cos(features)`, `r_i = -mean_m cos(image_embeds_i, text_embeds_m)` (minus as upstream),
    `r = (r - min r + 1e-6) / (max r - min r)` per sample, `L = diag(r) S diag(r)`; then Chen et
    al.'s greedy: `j = argmax d2`, `e = (L[j] - sum_t c_t[j] c_t) / sqrt(d2[j])`, `d2 -= e^2`, k
    times. features `(..., N, D)` projector outputs, image_embeds `(..., N, C)` and text_embeds
    `(..., M, C)` CLIP-space embeddings of the patches and of the instruction's M segments, k a
    count in [1, N] (upstream `visual_token_num`) -> `(..., k)` long indices in greedy pick order.
    Computed in float32 (float64 if any input is float64). Equal to
    `cdpruner_dpp_select(features, cdpruner_relevance(image_embeds, text_embeds), k)`, whose
    docstrings give the tie and rank rules and the differences from upstream (chiefly: per-sample
    min/max and text, pick order instead of sorted, k distinct picks beyond the kernel's rank).
    """
    check_tensor("features", features, 2, "(..., N, D)")
    _check_embeds(image_embeds, text_embeds)
    if image_embeds.shape[:-1] != features.shape[:-1]:
        raise ValueError(
            f"image_embeds shape {tuple(image_embeds.shape)} must match features shape {tuple(features.shape)} "
            f"in all but the last dim"
        )
    n, d = features.shape[-2:]
    k = check_k(k, n)
    dt = compute_dtype(features, image_embeds, text_embeds)
    lead = features.shape[:-2]
    rel = _relevance(image_embeds.to(dt), text_embeds.to(dt)).reshape(-1, n)
    unit = normalize(features.to(dt)).reshape(-1, n, d)
    return _dpp_greedy(unit, rel, k).reshape(*lead, k)


def _check_embeds(image_embeds: object, text_embeds: object) -> None:
    """Check `image_embeds (..., N, C)` and `text_embeds (..., M, C)` (same leading dims and C)."""
    check_tensor("image_embeds", image_embeds, 2, "(..., N, C)")
    check_tensor("text_embeds", text_embeds, 2, "(..., M, C)")
    check_same_lead("image_embeds", image_embeds, "text_embeds", text_embeds, 2, 2)
    if image_embeds.shape[-1] != text_embeds.shape[-1]:
        raise ValueError(
            f"embedding dim of image_embeds ({image_embeds.shape[-1]}) and text_embeds ({text_embeds.shape[-1]}) differ"
        )


def _relevance(image_embeds: Tensor, text_embeds: Tensor) -> Tensor:
    rel = -cosine(image_embeds, text_embeds).mean(dim=-1)  # (..., N)
    lo, hi = rel.amin(dim=-1, keepdim=True), rel.amax(dim=-1, keepdim=True)
    span = hi - lo
    return torch.where(span > 0, (rel - lo + _OFFSET) / span.masked_fill(span == 0, 1.0), 1.0)


def _first_near_max(key: Tensor, tie: Tensor) -> tuple[Tensor, Tensor]:
    """The lowest index whose key is within `tie` of its row's maximum, and that maximum: `(B, N)` -> `(B,)`, `(B,)`."""
    top = key.amax(dim=-1, keepdim=True)
    return (key >= top - tie).to(torch.uint8).argmax(dim=-1), top.squeeze(-1)


def _kernel_is_cheaper(b: int, n: int, d: int, k: int) -> bool:
    """Whether building the kernel beats the factor update, by a flop count (and `B N^2 <= 2^25`)."""
    kernel_cost = n * n * d / _GEMM_SPEEDUP + k * k * n / 2  # L, then sum_t c_t[j] c_t per step
    factor_cost = k * n * d + k * k * d  # B u per step, u re-orthogonalised twice against t q_s
    return b * n * n <= _KERNEL_MAX_ELEMENTS and kernel_cost < factor_cost


@torch.no_grad()
def _dpp_greedy(unit: Tensor, rel: Tensor, k: int, method: str = "auto") -> Tensor:
    """Picks `(B, k)` for unit rows `unit (B, N, D)` (zero rows allowed) and `rel (B, N) >= 0`.
    `method`: "auto" (the cheaper of the two by a flop count), "kernel" or "factor"."""
    b, n, d = unit.shape
    if method == "auto":
        method = "kernel" if _kernel_is_cheaper(b, n, d, k) else "factor"
    scale = rel.amax(dim=-1, keepdim=True)
    rel = rel / scale.masked_fill(scale == 0, 1.0)  # max 1: no overflow in r^2, the same picks
    factors = (unit * rel.unsqueeze(-1)).contiguous()  # (B, N, D) rows b_i = r_i f_i / |f_i|, L = B B^T
    diag = rel.square() * (unit != 0).any(dim=-1)  # (B, N) L_jj = r_j^2 S_jj, in [0, 1]
    tie = _TIE_ULPS * torch.finfo(unit.dtype).eps * diag.amax(dim=-1, keepdim=True)  # (B, 1)
    floor = torch.finfo(unit.dtype).eps ** 0.5 * diag  # (B, N) gains up to this are rounding
    taken = torch.zeros(b, n, dtype=torch.bool, device=unit.device)
    picks = torch.empty(b, k, dtype=torch.long, device=unit.device)
    state = _KernelState(factors, diag, k) if method == "kernel" else _FactorState(factors, diag, k)
    t = 0
    while t < k:
        gain = torch.where(state.d2 > floor, state.d2, -1.0).masked_fill_(taken, -1.0)  # (B, N)
        p, best = _first_near_max(gain, tie)
        active = best > 0  # (B,) samples still below their kernel's rank
        n_active = int(active.sum())
        if n_active == 0:
            break
        if n_active < b:
            p = torch.where(active, p, _first_near_max(diag.masked_fill(taken, -1.0), tie)[0])
        picks[:, t] = p
        taken.scatter_(1, p.unsqueeze(1), True)
        t += 1
        if t < k:
            state.step(p, active)
    rest = diag.masked_fill(taken, -1.0)  # (B, N) every sample is past its kernel's rank
    for s in range(t, k):
        p = _first_near_max(rest, tie)[0]
        picks[:, s] = p
        rest.scatter_(1, p.unsqueeze(1), -1.0)
    return picks


class _KernelState:
    """Chen et al.'s update on the built kernel: `e = (L[j] - sum_t c_t[j] c_t) / sqrt(d2[j])`, `d2 -= e^2`."""

    def __init__(self, factors: Tensor, diag: Tensor, k: int) -> None:
        b, n, _ = factors.shape
        self.kernel = torch.bmm(factors, factors.transpose(1, 2))  # (B, N, N) L
        self.kernel.diagonal(dim1=1, dim2=2).copy_(diag)
        self.c = torch.zeros(b, k, n, dtype=factors.dtype, device=factors.device)  # (B, k, N) the c_t
        self.d2 = diag.clone()  # (B, N) residual gains
        self.t = 0

    def step(self, p: Tensor, active: Tensor) -> None:
        """Take the picks `p (B,)` into the `c_t` and `d2`; the samples not `active` stay as they are."""
        t = self.t
        past = self.c[:, :t]  # (B, t, N)
        coef = past.gather(2, p.view(-1, 1, 1).expand(-1, t, 1)).transpose(1, 2)  # (B, 1, t) c_t[j]
        e = _rows(self.kernel, p.unsqueeze(1)).squeeze(1) - torch.bmm(coef, past).squeeze(1)  # (B, N)
        d2_p = self.d2.gather(1, p.unsqueeze(1)).squeeze(1)  # (B,)
        e = e * (active / torch.where(active, d2_p, 1.0).sqrt()).unsqueeze(-1)
        self.c[:, t] = e
        self.d2 -= e.square()
        self.t += 1


class _FactorState:
    """The same update from the factors: `e = B q`, `q = u / |u|` for `u` the residual of the picked
    `b_j` against the earlier `q` (so `|u|^2 = d2[j]` and `e = (L[j] - sum_t c_t[j] c_t) / sqrt(d2[j])`)."""

    def __init__(self, factors: Tensor, diag: Tensor, k: int) -> None:
        b, _, d = factors.shape
        self.factors = factors
        self.q = torch.zeros(b, k, d, dtype=factors.dtype, device=factors.device)  # (B, k, D) orthonormal q
        self.d2 = diag.clone()  # (B, N) residual gains
        self.t = 0

    def step(self, p: Tensor, active: Tensor) -> None:
        """Take the picks `p (B,)` into the `q` and `d2`; the samples not `active` stay as they are."""
        past = self.q[:, : self.t]  # (B, t, D)
        u = _rows(self.factors, p.unsqueeze(1))  # (B, 1, D)
        for _ in range(2):  # classical Gram-Schmidt, twice: orthogonal to rounding
            u = u - torch.bmm(torch.bmm(u, past.transpose(1, 2)), past)
        norm = torch.linalg.vector_norm(u, dim=-1).clamp_min(torch.finfo(u.dtype).tiny)  # (B, 1)
        q = u.squeeze(1) * (active.unsqueeze(-1) / norm)  # (B, D)
        self.q[:, self.t] = q
        self.d2 -= torch.bmm(self.factors, q.unsqueeze(-1)).squeeze(-1).square()
        self.t += 1


RELEVANCE = ("instruction", "none")


@register_pruner("cdpruner")
class CDPrunerPruner(FramePruner):
    """CDPruner on each frame (or the pooled history): the conditional DPP's `k` greedy MAP picks.

    Upstream's similarity space is the projector output, so the backends select on projected tokens
    (`projected`). Its relevance term compares CLIP image and text embeddings, which our towers
    lack; `relevance: instruction` (default) takes the closest faithful proxy, the projected visual
    tokens against the LLM's input embeddings of the instruction (`TokenBatch.text`), with
    upstream's sign and min-max per frame; `relevance: none` is the unconditional DPP (r = 1)."""

    projected = True

    def __init__(self, relevance: str = "instruction", **kwargs):
        super().__init__(**kwargs)
        if relevance not in RELEVANCE:
            raise ValueError(f"relevance must be one of {RELEVANCE}, got {relevance!r}")
        self.relevance = relevance
        self.requires = ("text",) if relevance == "instruction" else ()
        self._text: Tensor | None = None

    def _select(self, batch):
        if self.relevance == "instruction" and batch.text.shape[-1] != batch.features.shape[-1]:
            raise ValueError(
                f"cdpruner relevance 'instruction' compares visual tokens (dim {batch.features.shape[-1]}) with "
                f"the instruction embeddings (dim {batch.text.shape[-1]}): they must share the LLM space"
            )
        self._text = batch.text
        return super()._select(batch)

    def signal(self, features: Tensor, global_token: Tensor, attention: Tensor | None) -> Tensor | None:
        if self.relevance == "none":
            return torch.ones(features.shape[:-1], dtype=compute_dtype(features), device=features.device)
        text = self._text.reshape(self._text.shape[0], *[1] * (features.dim() - 3), *self._text.shape[1:])
        return cdpruner_relevance(features, text.expand(*features.shape[:-2], *self._text.shape[1:]))

    def choose(self, features: Tensor, signal: Tensor | None, k: int) -> Tensor:
        return cdpruner_dpp_select(features, signal, k)

"""Shared tensor helpers for the pruners: validation, dtype policy, cosine similarity, ordered top-k.

Every public pruner function validates its inputs with these helpers, so bad input raises a
`ValueError` that names the argument, the value and the valid range.
"""

from __future__ import annotations

import torch
from torch import Tensor


def compute_dtype(*tensors: Tensor) -> torch.dtype:
    """float64 if any input is float64, else float32 (fp16/bf16 inputs are computed in float32)."""
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def check_tensor(name: str, x: object, min_dim: int, last_dims: str) -> Tensor:
    """Check that `x` is a finite, non-empty floating tensor with at least `min_dim` dimensions."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {last_dims}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor, got dtype {x.dtype}")
    if x.dim() < min_dim:
        raise ValueError(f"{name} must have shape {last_dims} (at least {min_dim} dims), got shape {tuple(x.shape)}")
    if x.numel() == 0:
        raise ValueError(f"{name} must not be empty, got shape {tuple(x.shape)}")
    if not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):  # one pass when finite
        raise ValueError(f"{name} contains NaN or inf values; all entries must be finite")
    return x


def check_k(k: object, n: int, name: str = "k") -> int:
    """Check that the keep count is an integer in [1, n]."""
    if isinstance(k, bool) or not isinstance(k, int):
        if isinstance(k, Tensor) and k.numel() == 1 and not k.is_floating_point():
            k = int(k)
        else:
            raise ValueError(f"{name} must be an int in [1, {n}], got {k!r}")
    if not 1 <= k <= n:
        raise ValueError(f"{name} must be in [1, {n}] (the number of tokens), got {k}")
    return k


def check_int(name: str, value: object, low: int, high: int | None = None) -> int:
    """Check that `value` is an int in [low, high] (no upper bound when `high` is None)."""
    rng = f"in [{low}, {high}]" if high is not None else f">= {low}"
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an int {rng}, got {value!r}")
    if value < low or (high is not None and value > high):
        raise ValueError(f"{name} must be {rng}, got {value}")
    return value


def ascending_layers(layers: tuple) -> bool:
    """Whether `layers` are distinct ints >= 0 (no bools) in ascending order (decoder layer indices)."""
    ints = all(not isinstance(x, bool) and isinstance(x, int) and x >= 0 for x in layers)
    return ints and list(layers) == sorted(set(layers))


def check_real(name: str, value: object, low: float, high: float, low_open: bool = False) -> float:
    """Check that `value` is a real number in [low, high] (`(low, high]` with `low_open`)."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float))
    ok = ok and (low < value if low_open else low <= value) and value <= high
    if not ok:
        raise ValueError(f"{name} must be a number in {'(' if low_open else '['}{low:g}, {high:g}], got {value!r}")
    return float(value)


def check_fraction(name: str, value: object, low_open: bool = False, high_open: bool = False) -> float:
    """Check that `value` is a real number in [0, 1] (ends excluded where asked)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    value = float(value)
    ok = (value > 0 if low_open else value >= 0) and (value < 1 if high_open else value <= 1)
    if not ok:
        rng = ("(" if low_open else "[") + "0, 1" + (")" if high_open else "]")
        raise ValueError(f"{name} must be in {rng}, got {value}")
    return value


def check_features_and_scores(features: object, scores: object, name: str) -> None:
    """Check `features (..., N, D)` and a per-token `name (..., N)` (finite, matching shapes)."""
    check_tensor("features", features, 2, "(..., N, D)")
    check_tensor(name, scores, 1, "(..., N)")
    if features.shape[:-1] != scores.shape:
        raise ValueError(
            f"{name} shape {tuple(scores.shape)} must equal features shape without its last dim "
            f"{tuple(features.shape[:-1])}"
        )


def check_same_lead(name_a: str, a: Tensor, name_b: str, b: Tensor, trailing_a: int, trailing_b: int) -> None:
    """Check that the leading (batch) dimensions of `a` and `b` agree."""
    lead_a, lead_b = a.shape[: a.dim() - trailing_a], b.shape[: b.dim() - trailing_b]
    if lead_a != lead_b:
        raise ValueError(
            f"leading dims of {name_a} {tuple(a.shape)} and {name_b} {tuple(b.shape)} differ: "
            f"{tuple(lead_a)} vs {tuple(lead_b)}"
        )


def normalize(x: Tensor) -> Tensor:
    """Unit-normalise the last dim; a zero vector stays zero, so its cosine with anything is 0."""
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    return x / norm.clamp_min(torch.finfo(x.dtype).tiny)


def snap_(sim: Tensor) -> Tensor:
    """In place: a cosine within 64 ulps of 1 becomes exactly 1.

    A unit vector's dot product with its exact duplicate rounds to 1 +- a few ulps, differently by
    matrix-product shape; snapping makes duplicates exactly redundant (distinctness 0), so they
    tie and the lowest index wins, whatever kernel computed them.
    """
    return sim.masked_fill_(sim >= 1.0 - 64 * torch.finfo(sim.dtype).eps, 1.0)


def unit_cosine(a: Tensor, b: Tensor) -> Tensor:
    """Cosine matrix of unit rows `(..., N, D) x (..., M, D) -> (..., N, M)`, snapped at 1."""
    return snap_(a @ b.transpose(-1, -2))


def cosine(a: Tensor, b: Tensor) -> Tensor:
    """Cosine similarity matrix `(..., N, D) x (..., M, D) -> (..., N, M)` (0 for zero vectors)."""
    return unit_cosine(normalize(a), normalize(b))


def topk_lowest_index(scores: Tensor, k: int) -> Tensor:
    """Indices of the `k` largest scores in descending order; equal scores go to the lowest index."""
    return torch.sort(scores, dim=-1, descending=True, stable=True).indices[..., :k]


def gather_tokens(x: Tensor, index: Tensor) -> Tensor:
    """`x (..., N, D)`, `index (..., k)` -> `(..., k, D)`."""
    return torch.gather(x, -2, index.unsqueeze(-1).expand(*index.shape, x.shape[-1]))

"""Training-free visual token pruners: pure tensor functions plus a name registry.

`build_pruner(name, **kwargs)` makes a pruner; `pruner.select(TokenBatch)` returns a `Selection`.
"""

from . import (  # noqa: F401  (registers)
    cdpruner,
    dart,
    divprune,
    dycoke,
    fastervlm,
    fastv,
    fastvid,
    holitom,
    mustdrop,
    none,
    ours,
    pdrop,
    prunevid,
    random,
    sparsevlm,
    tome,
    visionzip,
    vispruner,
)
from .base import ClipPruner, FramePruner, LLMPruner, LLMStage, MeasuredLLMStage, Pruner, merge_into_kept
from .budget import keep_count
from .registry import build_pruner, list_pruners, register_pruner
from .types import LLMPrune, Selection, TokenBatch

__all__ = [
    "ClipPruner",
    "FramePruner",
    "LLMPrune",
    "LLMPruner",
    "LLMStage",
    "MeasuredLLMStage",
    "Pruner",
    "Selection",
    "TokenBatch",
    "build_pruner",
    "keep_count",
    "list_pruners",
    "merge_into_kept",
    "register_pruner",
]

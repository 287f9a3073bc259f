"""Model backends: VLN agents whose visual tokens a pruner selects, behind one contract (`models.base.Backend`).

`build_backend(name, **cfg)` makes one from a preset, `backend_class(name)` gives its class
(`from_pretrained` for checkpoints), `list_backends()` names them; `register_backend(name)` adds one.
"""

from __future__ import annotations

from . import navila, streamvln  # noqa: F401  (registers)
from .base import Backend, CallRecord, EpisodeState, backend_class, build_backend, list_backends, register_backend
from .navila import NaVILA
from .streamvln import StreamVLN

__all__ = [
    "Backend",
    "CallRecord",
    "EpisodeState",
    "NaVILA",
    "StreamVLN",
    "backend_class",
    "build_backend",
    "list_backends",
    "register_backend",
]

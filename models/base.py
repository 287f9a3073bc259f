"""The backend contract: what the eval loop, the server, the profiler and the trainer use of a VLN agent,
and the backend registry (`register_backend`, `build_backend`, `list_backends`).

A backend is a vision tower, a projector and an LLM with the original model's prompt and action parser.
An episode is `reset(instruction)`, then `act(rgb) -> action id` (VLN-CE: 0 STOP, 1 FORWARD, 2 LEFT,
3 RIGHT) every step; a model call (`call`) decodes the next actions into `queue` when it runs empty and
leaves a `CallRecord` in `last_call`.
"""

from __future__ import annotations

import abc
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from pruners import Pruner
from pruners.registry import Registry

from .frames import FrameCache
from .llm import check_llm_pruner


@dataclass(frozen=True)
class CallRecord:
    """One model call: the episode step it ran at, the memory frames it saw (episode frame indices, in
    prompt order; None: a black padding frame), the prompt length in tokens (visual tokens included), the
    decoded text, the kept visual tokens (indices into the current frame's N tokens and into the memory
    frames' T * N tokens; None: no selection before the LLM) and its wall time in ms."""

    step: int
    history: list[int | None]
    prompt_tokens: int
    output: str
    kept_current: list[int] | None = None
    kept_history: list[int] | None = None
    ms: float = 0.0

    @property
    def num_frames(self) -> int:
        """Frames in the call's prompt: the memory frames and the current one."""
        return len(self.history) + 1


@dataclass
class EpisodeState:
    """One episode's values of a backend's `EPISODE_STATE` attributes (those it lacks recorded as absent)
    and the LLM runner's next position: what a server swaps in and out per session."""

    values: dict[str, Any]
    position: int


class Backend(nn.Module, abc.ABC):
    """A VLN agent whose visual tokens a pruner selects. Subclasses build `vision` (a `SiglipTower`),
    `mm_projector`, `llm`, `runner` (its `LayerwiseLM`), `tokenizer` and `frames` (a `FrameCache`), call
    `set_pruner` and `reset("")` in `__init__`, and implement the abstract methods."""

    name: ClassVar[str] = ""  # the registry name, set by `register_backend`
    # the attributes one episode owns (with `runner.next_position`); subclasses add their own
    EPISODE_STATE: ClassVar[tuple[str, ...]] = (
        "instruction",
        "step_id",
        "queue",
        "frames",
        "last_call",
        "last_logits",
        "fallbacks",
    )
    # attributes filled lazily that are the same for every episode (never swapped)
    MODEL_CACHES: ClassVar[tuple[str, ...]] = ()
    # observations besides the RGB frame that `act` takes as keyword arguments (e.g. "depth", "pose")
    OBSERVATIONS: ClassVar[tuple[str, ...]] = ()

    stop_ids: set[int]  # token ids that end decoding (empty: always decode `max_new_tokens`)

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    @abc.abstractmethod
    def from_preset(cls, preset: str = "tiny", seed: int = 0, pruner: Pruner | None = None, **kwargs) -> "Backend":
        """A random-init model of a named size, seeded."""

    @classmethod
    @abc.abstractmethod
    def from_pretrained(
        cls,
        path: str,
        pruner: Pruner | None = None,
        dtype: str | torch.dtype = "bfloat16",
        device: str = "cpu",
        **kwargs,
    ) -> "Backend":
        """Load a released checkpoint folder offline, exactly as the authors' code reads it."""

    @abc.abstractmethod
    def save_pretrained(self, folder: str | Path, max_shard_bytes: int = 2**30) -> None:
        """Write the model in the released layout (what `from_pretrained` and the authors' loader read)."""

    # -- an episode ------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.llm.device

    def set_pruner(self, pruner: Pruner) -> None:
        """Use `pruner` from the next call on (weights and caches are untouched)."""
        check_llm_pruner(pruner, self.llm.config.num_hidden_layers)
        if pruner.needs_pooler:
            raise ValueError(
                f"pruner {pruner.name!r} reads the vision tower's pooling head (importance: pooler), but the "
                f"{type(self).__name__} tower has none (the released model drops SigLIP's head); valid: global_cosine, attention"
            )
        self.pruner = pruner
        if "attention" in pruner.requires and "frames" in self.__dict__:  # cached features must carry it
            self.frames.require_attention()

    MARKERS: ClassVar[tuple[str, ...]] = ()  # the prompt's placeholders (`<image>`, ...), beside the tokenizer's

    def check_instruction(self, instruction) -> str:
        """`instruction` if it is safe to put in the prompt, else a ValueError naming the problem: it must be a
        string of valid Unicode (no lone surrogates) without the prompt's placeholders or the tokenizer's special
        tokens, which would splice frames or end the user's turn where the user wrote text."""
        if not isinstance(instruction, str):
            raise ValueError(f"instruction must be a string, got {type(instruction).__name__}")
        try:
            instruction.encode("utf-8")
        except UnicodeEncodeError as err:
            raise ValueError(f"instruction is not valid Unicode text ({err.reason} at character {err.start})") from None
        special = set(self.MARKERS) | set(self.tokenizer.all_special_tokens) | set(self.tokenizer.get_added_vocab())
        found = sorted(m for m in special if m and m in instruction)
        if found:
            raise ValueError(
                f"instruction contains the model's special marker(s) {', '.join(map(repr, found[:5]))}, which the "
                f"prompt reserves for frames and turns; remove them"
            )
        return instruction

    def reset(self, instruction: str) -> None:
        """Start an episode (`check_instruction` first)."""
        self.instruction = self.check_instruction(instruction)
        self.fallbacks: dict[str, int] = {}  # this episode's departures from the authors' protocol (`fallback`)
        self.step_id = 0
        self.queue: list[int] = []
        self.frames.clear()
        self.pruner.reset()
        self.last_call: CallRecord | None = None
        self._instruction_embeds: Tensor | None = None

    def instruction_embeds(self) -> Tensor | None:
        """The LLM's input embeddings of the episode's instruction `(1, L, H)` when the pruner reads the
        instruction (`"text"` in its `requires`: CDPruner's relevance), else None; computed once an episode."""
        if "text" not in self.pruner.requires:
            return None
        if self._instruction_embeds is None:
            ids = self.tokenizer(self.instruction, add_special_tokens=False).input_ids or [self.tokenizer.eos_token_id]
            self._instruction_embeds = self.llm.get_input_embeddings()(torch.tensor([ids], device=self.device))
        return self._instruction_embeds

    def act(self, rgb: np.ndarray | Callable[[], np.ndarray]) -> int:
        """Observe one RGB frame `(H, W, 3)` uint8 (or a zero-argument callable that renders it when the model
        first reads it, `FrameCache.add`) and return the next action id."""
        self.frames.add(rgb)
        if not self.queue:
            start = time.perf_counter()
            self.queue = self.call()
            self.last_call = dataclasses.replace(self.last_call, ms=(time.perf_counter() - start) * 1e3)
        self.step_id += 1
        return self.queue.pop(0)

    def fallback(self, name: str) -> None:
        """Count one step where the authors' code would have crashed or leaked state and this backend went on
        (`name`, e.g. `unparsed_answer`); an episode's counts go into its record and the run's summary."""
        self.fallbacks[name] = self.fallbacks.get(name, 0) + 1

    def end_episode(self) -> dict[str, int]:
        """The episode is over: its fallback counts (an action queue left over counts as `queue_dropped` where
        `QUEUE_LEAKS`: the authors' loop would have executed it in the next episode)."""
        if self.QUEUE_LEAKS and self.queue:
            self.fallback("queue_dropped")
        return dict(self.fallbacks)

    QUEUE_LEAKS: ClassVar[bool] = False

    @abc.abstractmethod
    def call(self) -> list[int]:
        """Run the model on the latest frame: set `last_call` and return the parsed actions."""

    @abc.abstractmethod
    def llm_tokens_per_frame(self, in_llm: bool) -> int:
        """Visual tokens a frame puts into the prompt without pruning (`in_llm`: with an in-LLM pruner,
        which sees every frame's whole grid)."""

    # -- episode state for servers ---------------------------------------------------------------
    def episode_state(self) -> EpisodeState:
        """The current episode's state (see `EpisodeState`)."""
        return EpisodeState(
            {k: self.__dict__[k] for k in self.EPISODE_STATE if k in self.__dict__}, self.runner.next_position
        )

    def restore_episode(self, state: EpisodeState) -> None:
        """Make `state`'s episode the current one."""
        for k in self.EPISODE_STATE:
            if k in state.values:
                setattr(self, k, state.values[k])
            else:
                self.__dict__.pop(k, None)
        self.runner.next_position = state.position

    def new_episode(self, instruction: str) -> EpisodeState:
        """Start an episode with a frame cache of its own and return its state."""
        self.frames = FrameCache(self.frames.encode, self.frames.image_size)
        self.reset(instruction)
        return self.episode_state()


BACKENDS = Registry("backend", base=Backend, set_name=True)
register_backend = BACKENDS.register  # class decorator: a `Backend` subclass under `name` (= conf/model/<name>.yaml)
list_backends = BACKENDS.names
backend_class = BACKENDS.get  # the registered class of a name (`from_pretrained` for checkpoints)


def build_backend(name: str, preset: str = "tiny", **cfg) -> Backend:
    """A backend by registry name, random-init from a preset (checkpoint loading: `from_pretrained`)."""
    return backend_class(name).from_preset(preset, **cfg)
